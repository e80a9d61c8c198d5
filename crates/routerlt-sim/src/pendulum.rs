//! Gymnasium `Pendulum-v1`, reproduced exactly (the known-answer RL check).
//!
//! Dynamics, cost and limits follow gymnasium's `classic_control/pendulum.py`: g = 10, m = l = 1, dt = 0.05,
//! max speed 8, max torque 2, semi-implicit Euler, the cost evaluated on the *pre-step* state, θ never wrapped in
//! the state, a 200-step time limit. Only the reset RNG differs (ChaCha8 instead of numpy's PCG64), so a seed gives
//! a different start than gymnasium's, but any exact start set through [`ResetOptions::init_state`] evolves
//! identically.

use crate::{SimConfig, SimEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use routerlt_core::{Env, EnvError, EnvSpec, Observation, ResetOptions, Step, StepInfo, check_action};

/// g, gravitational acceleration (gymnasium default `g=10.0`).
pub const G: f64 = 10.0;
/// m, pendulum mass.
pub const M: f64 = 1.0;
/// l, pendulum length.
pub const L: f64 = 1.0;
/// dt, integration step in seconds.
pub const DT: f64 = 0.05;
/// Maximum angular speed |θ̇|.
pub const MAX_SPEED: f64 = 8.0;
/// Maximum torque |u|.
pub const MAX_TORQUE: f64 = 2.0;
/// Time limit in steps (gymnasium registers `max_episode_steps=200`).
pub const MAX_STEPS: u32 = 200;

/// Wrap an angle into [−π, π) exactly as gymnasium's `angle_normalize` (`((x + π) % 2π) − π`, Python's floored
/// modulo).
pub fn angle_normalize(x: f64) -> f64 {
    (x + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

/// One pendulum transition from state `(th, thdot)` under torque `u` (already clamped).
/// Returns `(new_th, new_thdot, cost)`.
pub fn dynamics(th: f64, thdot: f64, u: f64) -> (f64, f64, f64) {
    let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * (u * u);
    let newthdot = thdot + (3.0 * G / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT;
    let newthdot = newthdot.clamp(-MAX_SPEED, MAX_SPEED);
    let newth = th + newthdot * DT;
    (newth, newthdot, cost)
}

/// The pendulum env. Observation proprio = `[cos θ, sin θ, θ̇]` as `f32`; no cameras; `info.state = [θ, θ̇]`.
pub struct Pendulum {
    spec: EnvSpec,
    th: f64,
    thdot: f64,
    t: u32,
    running: bool,
    noise: f32,
    rng: ChaCha8Rng,
}

impl Pendulum {
    /// A pendulum env; `cfg.expert_noise` is the σ of the swing-up expert's Gaussian torque noise (in action units).
    pub fn new(cfg: &SimConfig) -> Self {
        let spec = EnvSpec {
            name: "pendulum".into(),
            action_dim: 1,
            action_low: vec![-MAX_TORQUE as f32],
            action_high: vec![MAX_TORQUE as f32],
            proprio_dim: 3,
            cameras: vec![],
            phase_names: vec![],
            critical_phases: vec![],
            control_hz: (1.0 / DT) as f32,
            max_steps: MAX_STEPS,
        };
        Self {
            spec,
            th: 0.0,
            thdot: 0.0,
            t: 0,
            running: false,
            noise: cfg.expert_noise,
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    /// The current state `(θ, θ̇)`.
    pub fn state(&self) -> (f64, f64) {
        (self.th, self.thdot)
    }

    fn observation(&self) -> Observation {
        Observation {
            t: self.t as u64,
            images: vec![],
            proprio: vec![self.th.cos() as f32, self.th.sin() as f32, self.thdot as f32],
            instruction: "swing the pendulum up and balance it".into(),
        }
    }

    fn info(&self, clamped: bool) -> StepInfo {
        StepInfo {
            privileged_phase: None,
            stages: Default::default(),
            state: Some(vec![self.th, self.thdot]),
            action_clamped: clamped,
        }
    }
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        // The expert's noise stream is seeded from the episode seed too, so expert rollouts are reproducible.
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        match &options.init_state {
            Some(s) => {
                if s.len() != 2 {
                    return Err(EnvError::BadOption(format!(
                        "init_state: pendulum expects [th, thdot], got {} values",
                        s.len()
                    )));
                }
                if !s.iter().all(|v| v.is_finite()) {
                    return Err(EnvError::BadOption("init_state: values must be finite".into()));
                }
                self.th = s[0];
                self.thdot = s[1];
            }
            None => {
                self.th = self.rng.random_range(-std::f64::consts::PI..=std::f64::consts::PI);
                self.thdot = self.rng.random_range(-1.0..=1.0);
            }
        }
        if let Some(e) = &options.entry_state {
            return Err(EnvError::BadOption(format!("entry_state {e:?}: pendulum has no phase-entry states")));
        }
        self.t = 0;
        self.running = true;
        Ok((self.observation(), self.info(false)))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if !self.running {
            return Err(EnvError::NotRunning);
        }
        check_action(&self.spec, action)?;
        let mut a = [action[0]];
        let clamped = self.spec.clamp_action(&mut a);
        let (th, thdot, cost) = dynamics(self.th, self.thdot, a[0] as f64);
        self.th = th;
        self.thdot = thdot;
        self.t += 1;
        let truncated = self.t >= MAX_STEPS;
        if truncated {
            self.running = false;
        }
        Ok(Step {
            observation: self.observation(),
            reward: (-cost) as f32,
            terminated: false,
            truncated,
            info: self.info(clamped),
        })
    }
}

impl SimEnv for Pendulum {
    /// Energy-shaping swing-up (pump H = ½θ̇² + 15 cos θ towards its upright value 15) and a PD catch near the top.
    fn expert_action(&mut self) -> Vec<f32> {
        let thn = angle_normalize(self.th);
        let h = 0.5 * self.thdot * self.thdot + 1.5 * G / L * self.th.cos();
        let h_up = 1.5 * G / L;
        let u = if thn.abs() < 0.6 {
            -(10.0 * thn + 2.0 * self.thdot)
        } else {
            // dH/dt = 3 u θ̇: push along θ̇ while H is short of the upright energy.
            let s = if self.thdot >= 0.0 { 1.0 } else { -1.0 };
            2.0 * s * (h_up - h).signum()
        };
        let mut u = u as f32;
        if self.noise > 0.0 {
            let n = Normal::new(0.0f32, self.noise).expect("finite σ");
            u += n.sample(&mut self.rng);
        }
        vec![u.clamp(-MAX_TORQUE as f32, MAX_TORQUE as f32)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env_at(th: f64, thdot: f64) -> Pendulum {
        let mut e = Pendulum::new(&SimConfig::default());
        let o = ResetOptions { init_state: Some(vec![th, thdot]), ..Default::default() };
        e.reset(0, &o).unwrap();
        e
    }

    #[test]
    fn step_matches_hand_computation() {
        // th = 1, thdot = 0.5, u = 1:
        // cost = 1 + 0.1·0.25 + 0.001 = 1.026
        // thdot' = 0.5 + (15 sin 1 + 3)·0.05 = 0.5 + (12.622064 + 3)·0.05 = 1.2811032…
        // th' = 1 + 1.2811032·0.05 = 1.06405516…
        let mut e = env_at(1.0, 0.5);
        let s = e.step(&[1.0]).unwrap();
        let (th, thdot) = e.state();
        let expect_thdot = 0.5 + (15.0 * 1.0f64.sin() + 3.0) * 0.05;
        assert!((thdot - expect_thdot).abs() < 1e-15);
        assert!((thdot - 1.281_103_2).abs() < 1e-6);
        assert!((th - (1.0 + expect_thdot * 0.05)).abs() < 1e-15);
        assert!((s.reward - (-1.026f32)).abs() < 1e-6);
        assert_eq!(s.observation.proprio, vec![th.cos() as f32, th.sin() as f32, thdot as f32]);
        assert_eq!(s.info.state, Some(vec![th, thdot]));
        assert!(!s.info.action_clamped);
    }

    #[test]
    fn cost_uses_pre_step_state_and_wrapped_angle() {
        // th = 3π/2 wraps to −π/2 in the cost, but the state is never wrapped.
        let th0 = 1.5 * std::f64::consts::PI;
        let mut e = env_at(th0, 0.0);
        let s = e.step(&[0.0]).unwrap();
        let expect = -(std::f64::consts::FRAC_PI_2.powi(2));
        assert!((s.reward as f64 - expect).abs() < 1e-6);
        assert!(e.state().0 > std::f64::consts::PI);
    }

    #[test]
    fn torque_and_speed_are_clipped() {
        let mut e = env_at(0.0, 7.9);
        let s = e.step(&[5.0]).unwrap();
        assert!(s.info.action_clamped);
        // u clipped to 2: thdot' = 7.9 + 6·0.05 = 8.2 → clipped to 8.
        assert_eq!(e.state().1, 8.0);
        // cost charged the clipped torque: 0 + 0.1·7.9² + 0.001·4
        assert!((s.reward as f64 + (0.1 * 7.9 * 7.9 + 0.004)).abs() < 1e-5);
    }

    #[test]
    fn truncates_at_200_and_then_refuses() {
        let mut e = env_at(0.3, 0.0);
        for i in 0..200 {
            let s = e.step(&[0.0]).unwrap();
            assert!(!s.terminated);
            assert_eq!(s.truncated, i == 199);
        }
        assert_eq!(e.step(&[0.0]), Err(EnvError::NotRunning));
    }

    #[test]
    fn bad_actions_are_errors() {
        let mut e = env_at(0.0, 0.0);
        assert!(matches!(e.step(&[]), Err(EnvError::ActionLength { expected: 1, got: 0 })));
        assert!(matches!(e.step(&[f32::NAN]), Err(EnvError::NonFiniteAction { index: 0 })));
        assert!(matches!(e.step(&[f32::INFINITY]), Err(EnvError::NonFiniteAction { index: 0 })));
        let bad = ResetOptions { init_state: Some(vec![1.0]), ..Default::default() };
        assert!(matches!(e.reset(0, &bad), Err(EnvError::BadOption(_))));
    }

    #[test]
    fn reset_distribution_within_bounds_and_seeded() {
        let mut e = Pendulum::new(&SimConfig::default());
        for seed in 0..50 {
            e.reset(seed, &ResetOptions::default()).unwrap();
            let (th, thdot) = e.state();
            assert!(th.abs() <= std::f64::consts::PI && thdot.abs() <= 1.0);
        }
        e.reset(7, &ResetOptions::default()).unwrap();
        let a = e.state();
        e.reset(7, &ResetOptions::default()).unwrap();
        assert_eq!(a, e.state());
    }

    #[test]
    fn expert_swings_up_and_balances() {
        let mut e = Pendulum::new(&SimConfig::default());
        for seed in 0..10 {
            e.reset(seed, &ResetOptions::default()).unwrap();
            let mut ret = 0.0;
            let mut last;
            loop {
                let a = e.expert_action();
                let s = e.step(&a).unwrap();
                ret += s.reward;
                last = s.reward;
                if s.truncated {
                    break;
                }
            }
            assert!(last > -0.01, "seed {seed}: not balanced at the end (reward {last})");
            assert!(ret > -400.0, "seed {seed}: return {ret}");
        }
    }
}
