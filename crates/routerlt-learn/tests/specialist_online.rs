//! Phase-local training through the core runtime, on scripted stand-ins (a 1-D "line" task with privileged
//! phases approach → pickup → transport and a constant-velocity generalist).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use routerlt_core::{
    ActionChunk, ControllerError, ControllerId, Encoding, Env, EnvError, EnvSpec, Generalist, GeneralistSpec,
    Observation, PrivilegedSelector, ResetOptions, Runtime, RuntimeConfig, StabilizerParams, StageFlags, Step,
    StepInfo,
};
use routerlt_learn::replay::{ReplayBuffer, Source, Transition};
use routerlt_learn::specialist::online::{Mode, PhaseTask, UpdatePlan, run_phase_episode};
use routerlt_learn::specialist::{Learner, SpecialistConfig};

struct Line {
    spec: EnvSpec,
    x: f32,
    t: u64,
}

impl Line {
    fn new() -> Self {
        let spec = EnvSpec {
            name: "line".into(),
            action_dim: 1,
            action_low: vec![-1.0],
            action_high: vec![1.0],
            proprio_dim: 1,
            cameras: vec![],
            phase_names: ["approach", "pickup", "transport"].map(String::from).to_vec(),
            critical_phases: vec!["pickup".into()],
            control_hz: 20.0,
            max_steps: 60,
        };
        Self { spec, x: 0.0, t: 0 }
    }
    fn obs(&self) -> (Observation, StepInfo) {
        let phase = if self.x < 0.5 {
            0
        } else if self.x < 1.0 {
            1
        } else {
            2
        };
        let stages = StageFlags { picked: self.x >= 1.0, success: self.x >= 1.5, ..Default::default() };
        let o = Observation { t: self.t, images: vec![], proprio: vec![self.x], instruction: "go".into() };
        (o, StepInfo { privileged_phase: Some(phase), stages, ..Default::default() })
    }
}

impl Env for Line {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64, _: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        self.x = (seed % 3) as f32 * 0.05;
        self.t = 0;
        Ok(self.obs())
    }
    fn step(&mut self, a: &[f32]) -> Result<Step, EnvError> {
        self.x += 0.1 * a[0].clamp(-1.0, 1.0);
        self.t += 1;
        let (observation, info) = self.obs();
        Ok(Step { observation, reward: 0.0, terminated: info.stages.success, truncated: self.t >= 60, info })
    }
}

/// z = [x, 1]; the proposal is H = 4 rows of +0.5.
struct Slow;

impl Generalist for Slow {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec { horizon: 4, action_dim: 1, latent_dim: 2 }
    }
    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        out.z = vec![obs.proprio[0], 1.0];
        out.t = obs.t;
        Ok(())
    }
    fn propose(&mut self, _: &Observation, _: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        *out = ActionChunk::repeat(&[0.5], 4);
        Ok(())
    }
}

fn setup() -> (Line, Runtime, PrivilegedSelector, Learner, PhaseTask) {
    let env = Line::new();
    let rt = Runtime::new(RuntimeConfig {
        delta_r: 1,
        c_vla: 4,
        c_spec: 2,
        window: 1,
        stride: 1,
        latent_dim: 2,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: 1,
        action_low: vec![-1.0],
        action_high: vec![1.0],
        hold_action: None,
    })
    .unwrap();
    let sel = PrivilegedSelector::from_spec(env.spec());
    let mut cfg = SpecialistConfig::new(2, 1, 2, vec![-1.0], vec![1.0]);
    cfg.actor_hidden = vec![16];
    cfg.critic_hidden = vec![16];
    cfg.batch_size = 8;
    let learner = Learner::new(cfg).unwrap();
    let task = PhaseTask {
        controller: ControllerId::specialist(0),
        phase: 1,
        full_trajectory: false,
        reset: ResetOptions::default(),
    };
    (env, rt, sel, learner, task)
}

const NO_UPDATES: UpdatePlan = UpdatePlan { utd: 0, offline_fraction: 0.5, min_online: 1 };

#[test]
fn warmup_episode_covers_exactly_the_phase_window_and_ends_at_phase_exit() {
    let (mut env, mut rt, mut sel, mut learner, task) = setup();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let offline = ReplayBuffer::new(3, 2, 1, 100);
    let mut online = ReplayBuffer::new(3, 2, 1, 100);
    let mut got: Vec<Transition> = Vec::new();
    let out = run_phase_episode(
        &mut env,
        &mut rt,
        &mut Slow,
        &mut sel,
        &mut learner,
        &task,
        Mode::Reference,
        2,
        0,
        &mut rng,
        &offline,
        &mut online,
        NO_UPDATES,
        true,
        &mut got,
    )
    .unwrap();
    // x: 0 → 0.5 under the VLA (10 steps of 0.05), then the pickup window 0.5 → 1.0 (10 steps).
    assert!(out.success);
    assert_eq!(out.owned_steps, 10);
    assert_eq!(out.steps, 20);
    assert!(online.is_empty(), "warm-up data goes to the offline sink only");
    // Δ_b = 2 over 10 owned steps: 5 anchors, every window of C = 2, only the last one is done with reward 1.
    assert_eq!(got.len(), 5);
    assert!(got.iter().all(|t| t.len() == 2 && t.source == Source::Offline));
    assert!(got.iter().all(|t| t.controllers.iter().all(|c| *c == ControllerId::GENERALIST)));
    assert!(got.iter().all(|t| (0.45..1.0).contains(&t.state[0])));
    let last = got.last().unwrap();
    assert!(last.done && last.rewards == vec![0.0, 1.0]);
    assert!(got[..4].iter().all(|t| !t.done && t.rewards == vec![0.0, 0.0]));
    // The reference stored is the generalist's ã_t = ã^VLA_{t,1:C}.
    assert_eq!(last.reference, vec![0.5, 0.5]);
}

#[test]
fn online_episodes_update_between_steps_and_are_deterministic() {
    let run = || {
        let (mut env, mut rt, mut sel, mut learner, task) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut offline = ReplayBuffer::new(3, 2, 1, 100);
        let mut online = ReplayBuffer::new(3, 2, 1, 100);
        let mut sink = Vec::new();
        run_phase_episode(
            &mut env,
            &mut rt,
            &mut Slow,
            &mut sel,
            &mut learner,
            &task,
            Mode::Reference,
            1,
            1,
            &mut rng,
            &offline.clone(),
            &mut online,
            NO_UPDATES,
            true,
            &mut sink,
        )
        .unwrap();
        for t in sink.drain(..) {
            offline.push(t).unwrap();
        }
        let plan = UpdatePlan { utd: 2, offline_fraction: 0.5, min_online: 1 };
        let mut outs = Vec::new();
        for ep in 0..3 {
            outs.push(
                run_phase_episode(
                    &mut env,
                    &mut rt,
                    &mut Slow,
                    &mut sel,
                    &mut learner,
                    &task,
                    Mode::Explore,
                    1,
                    10 + ep,
                    &mut rng,
                    &offline,
                    &mut online,
                    plan,
                    false,
                    &mut sink,
                )
                .unwrap(),
            );
        }
        let mean = learner.act_mean(&[0.7, 1.0, 0.7], &[0.5, 0.5]);
        (outs, online.items().to_vec(), mean)
    };
    let (a, buf_a, mean_a) = run();
    // UTD 2 on every owned step once the online buffer holds a transition (from the first window on).
    assert!(a.iter().all(|o| o.owned_steps > 0 && o.updates > 0 && o.updates <= 2 * o.owned_steps));
    assert!(a[1..].iter().all(|o| o.updates == 2 * o.owned_steps), "{a:?}");
    assert!(
        buf_a.iter().all(|t| t.source == Source::Online && t.controllers.iter().all(|c| *c == ControllerId(1)))
    );
    let (b, buf_b, mean_b) = run();
    assert_eq!(a, b);
    assert_eq!(buf_a, buf_b);
    assert_eq!(mean_a, mean_b);
}
