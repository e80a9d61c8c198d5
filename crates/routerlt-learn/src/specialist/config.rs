//! Hyper-parameters of one RL specialist π_k and the coefficient schedules λ_Q(n), λ_ref(n).

use serde::{Deserialize, Serialize};
use std::fmt;

/// A coefficient scheduled over the actor update step n.
///
/// RLinf's RLT recipe holds the coefficient for a while and then ramps it linearly
/// (`bc 7.0 / q 0.05` for 20k updates, then a linear ramp to `bc 2.5 / q 0.45` over 50k), which is
/// [`Schedule::Linear`] with `start = 20_000`, `end = 70_000`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Schedule {
    /// The same value at every step.
    Constant {
        /// The value.
        value: f32,
    },
    /// `from` until step `start`, linear to `to` at step `end`, `to` afterwards.
    Linear {
        /// Value before `start`.
        from: f32,
        /// Value from `end` on.
        to: f32,
        /// First step of the ramp.
        start: u64,
        /// Last step of the ramp.
        end: u64,
    },
}

impl Schedule {
    /// The coefficient at actor update step `n`.
    pub fn at(&self, n: u64) -> f32 {
        match *self {
            Self::Constant { value } => value,
            Self::Linear { from, to, start, end } => {
                if n <= start {
                    from
                } else if n >= end {
                    to
                } else {
                    let frac = (n - start) as f64 / (end - start) as f64;
                    (from as f64 + (to as f64 - from as f64) * frac) as f32
                }
            }
        }
    }

    /// The same schedule with every value multiplied by `k` (the CLI's `--lambda-q-scale`).
    pub fn scaled(self, k: f32) -> Self {
        match self {
            Self::Constant { value } => Self::Constant { value: value * k },
            Self::Linear { from, to, start, end } => Self::Linear { from: from * k, to: to * k, start, end },
        }
    }

    fn validate(&self, name: &str) -> Result<(), ConfigError> {
        match *self {
            Self::Constant { value } if !value.is_finite() => {
                Err(ConfigError(format!("{name}: value {value} is not finite")))
            }
            Self::Linear { from, to, .. } if !from.is_finite() || !to.is_finite() => {
                Err(ConfigError(format!("{name}: from/to must be finite")))
            }
            Self::Linear { start, end, .. } if end < start => {
                Err(ConfigError(format!("{name}: end {end} is before start {start}")))
            }
            _ => Ok(()),
        }
    }
}

/// An invalid specialist configuration; the message names the field.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError(pub String);

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid specialist config: {}", self.0)
    }
}

impl std::error::Error for ConfigError {}

/// Everything that defines a specialist's networks and its learner (stored as `config.json` beside the weights).
///
/// Defaults follow RLT / RLinf and Q-chunking (DESIGN §4): γ 0.99, τ 0.005, lr 3e-4, batch 256, 2×256 MLPs,
/// LayerNorm in the critics, reference dropout 0.5, 2 critic updates per actor update.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpecialistConfig {
    /// d_z, the width of the RL-token state z_t.
    pub latent_dim: usize,
    /// Dimension of q_t.
    pub proprio_dim: usize,
    /// d_a.
    pub action_dim: usize,
    /// C, the specialist chunk length.
    pub chunk_len: usize,
    /// Lower action bound per component (the actor mean is squashed into [low, high]).
    pub action_low: Vec<f32>,
    /// Upper action bound per component.
    pub action_high: Vec<f32>,
    /// Hidden widths of the actor MLP.
    pub actor_hidden: Vec<usize>,
    /// Hidden widths of each critic MLP (each hidden layer is followed by LayerNorm).
    pub critic_hidden: Vec<usize>,
    /// Fixed standard deviation σ of the Gaussian actor, in units of the half action range.
    pub action_std: f32,
    /// Clip of the next-action noise in the TD target, in units of the half action range.
    pub target_noise_clip: f32,
    /// γ.
    pub gamma: f32,
    /// τ, the Polyak rate of the target critics.
    pub tau: f32,
    /// Adam learning rate of the actor.
    pub actor_lr: f64,
    /// Adam learning rate of the critics.
    pub critic_lr: f64,
    /// Mini-batch size.
    pub batch_size: usize,
    /// p_drop: probability that the actor's reference input is zeroed during training.
    pub ref_dropout: f32,
    /// λ_Q(n).
    pub lambda_q: Schedule,
    /// λ_ref(n).
    pub lambda_ref: Schedule,
    /// λ_Δ, the weight of the temporal-smoothness penalty L_Δ.
    pub lambda_delta: f32,
    /// Critic updates per actor update.
    pub critic_updates_per_actor: u32,
    /// Seed of the weight initialisation.
    pub seed: u64,
}

impl SpecialistConfig {
    /// Defaults for a specialist on the given dimensions with action bounds `[low, high]`.
    pub fn new(
        latent_dim: usize,
        proprio_dim: usize,
        chunk_len: usize,
        action_low: Vec<f32>,
        action_high: Vec<f32>,
    ) -> Self {
        Self {
            latent_dim,
            proprio_dim,
            action_dim: action_low.len(),
            chunk_len,
            action_low,
            action_high,
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            action_std: 0.1,
            target_noise_clip: 0.25,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            batch_size: 256,
            ref_dropout: 0.5,
            // RLinf-style: anchored to the reference early, return-seeking later.
            lambda_q: Schedule::Linear { from: 0.05, to: 0.45, start: 2_000, end: 10_000 },
            lambda_ref: Schedule::Linear { from: 7.0, to: 2.5, start: 2_000, end: 10_000 },
            lambda_delta: 0.0,
            critic_updates_per_actor: 2,
            seed: 0,
        }
    }

    /// Dimension of s = (z, q).
    pub fn state_dim(&self) -> usize {
        self.latent_dim + self.proprio_dim
    }

    /// C · d_a, the flattened chunk width.
    pub fn chunk_dim(&self) -> usize {
        self.chunk_len * self.action_dim
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |f: &str, why: String| Err(ConfigError(format!("{f}: {why}")));
        if self.action_dim == 0 {
            return bad("action_dim", "must be ≥ 1".into());
        }
        if self.action_low.len() != self.action_dim || self.action_high.len() != self.action_dim {
            return bad(
                "action_low/action_high",
                format!(
                    "lengths {}/{} differ from action_dim {}",
                    self.action_low.len(),
                    self.action_high.len(),
                    self.action_dim
                ),
            );
        }
        if let Some(i) = (0..self.action_dim).find(|&i| {
            !(self.action_low[i].is_finite() && self.action_high[i].is_finite())
                || self.action_low[i] >= self.action_high[i]
        }) {
            return bad("action_low/action_high", format!("component {i} is not a finite low < high"));
        }
        if self.chunk_len == 0 {
            return bad("chunk_len", "C must be ≥ 1".into());
        }
        if self.state_dim() == 0 {
            return bad("latent_dim/proprio_dim", "the state s = (z, q) is empty".into());
        }
        if self.actor_hidden.contains(&0) || self.critic_hidden.contains(&0) {
            return bad("actor_hidden/critic_hidden", "a hidden width is 0".into());
        }
        if !(self.action_std.is_finite() && self.action_std >= 0.0) {
            return bad("action_std", format!("{} is not ≥ 0", self.action_std));
        }
        if !(self.target_noise_clip.is_finite() && self.target_noise_clip >= 0.0) {
            return bad("target_noise_clip", format!("{} is not ≥ 0", self.target_noise_clip));
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma", format!("{} is not in [0, 1]", self.gamma));
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", format!("{} is not in (0, 1]", self.tau));
        }
        if !(self.actor_lr > 0.0 && self.actor_lr.is_finite()) {
            return bad("actor_lr", format!("{} is not > 0", self.actor_lr));
        }
        if !(self.critic_lr > 0.0 && self.critic_lr.is_finite()) {
            return bad("critic_lr", format!("{} is not > 0", self.critic_lr));
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be ≥ 1".into());
        }
        if !(0.0..=1.0).contains(&self.ref_dropout) {
            return bad("ref_dropout", format!("{} is not in [0, 1]", self.ref_dropout));
        }
        if !self.lambda_delta.is_finite() {
            return bad("lambda_delta", "not finite".into());
        }
        if self.critic_updates_per_actor == 0 {
            return bad("critic_updates_per_actor", "must be ≥ 1".into());
        }
        self.lambda_q.validate("lambda_q")?;
        self.lambda_ref.validate("lambda_ref")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_schedule_holds_then_ramps_then_holds() {
        let s = Schedule::Linear { from: 7.0, to: 2.5, start: 10, end: 20 };
        assert_eq!(s.at(0), 7.0);
        assert_eq!(s.at(10), 7.0);
        assert!((s.at(15) - 4.75).abs() < 1e-6);
        assert_eq!(s.at(20), 2.5);
        assert_eq!(s.at(1_000), 2.5);
    }

    #[test]
    fn zero_length_ramp_is_a_step() {
        let lin = Schedule::Linear { from: 2.0, to: 4.0, start: 10, end: 20 };
        assert_eq!(lin.scaled(0.5).at(15), 1.5);
        assert_eq!(Schedule::Constant { value: 3.0 }.scaled(0.0).at(7), 0.0);
        let s = Schedule::Linear { from: 1.0, to: 0.0, start: 5, end: 5 };
        assert_eq!(s.at(5), 1.0);
        assert_eq!(s.at(6), 0.0);
    }

    #[test]
    fn defaults_validate_and_bad_fields_are_named() {
        let c = SpecialistConfig::new(4, 3, 5, vec![-1.0; 2], vec![1.0; 2]);
        c.validate().unwrap();
        let mut bad = c.clone();
        bad.tau = 0.0;
        assert!(bad.validate().unwrap_err().0.starts_with("tau"));
        let mut bad = c.clone();
        bad.action_high = vec![1.0];
        assert!(bad.validate().unwrap_err().0.contains("action_low/action_high"));
        let mut bad = c;
        bad.lambda_ref = Schedule::Linear { from: 1.0, to: 0.0, start: 5, end: 4 };
        assert!(bad.validate().unwrap_err().0.starts_with("lambda_ref"));
    }
}
