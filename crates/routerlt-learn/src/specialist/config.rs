//! Hyper-parameters of one RL specialist π_k and the coefficient schedules λ_Q(n), λ_ref(n).

use crate::Error;
use serde::{Deserialize, Serialize};

/// A coefficient scheduled over training: over the actor update step n ([`Schedule::Linear`]) or over the
/// fraction of the online budget spent ([`Schedule::Progress`]).
///
/// RLinf's RLT recipe holds the coefficient for a while and then ramps it linearly
/// (`bc 7.0 / q 0.05` for 20k updates, then a linear ramp to `bc 2.5 / q 0.45` over 50k), which is
/// [`Schedule::Linear`] with `start = 20_000`, `end = 70_000`. A step-count schedule only means something when the
/// run is known to reach its end; the default is therefore [`Schedule::Progress`], whose ramp is placed on the
/// fraction of the online episodes done, so it reaches its end value in every run whatever the budget.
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
    /// `from` until the fraction `start` of the online budget, linear to `to` at the fraction `end`, `to`
    /// afterwards (fractions in [0, 1]; the offline fit is at 0).
    Progress {
        /// Value before `start`.
        from: f32,
        /// Value from `end` on.
        to: f32,
        /// Budget fraction where the ramp starts.
        start: f32,
        /// Budget fraction where the ramp ends.
        end: f32,
    },
}

impl Schedule {
    /// The coefficient at actor update step `n` (a [`Schedule::Progress`] is read at its start value).
    pub fn at(&self, n: u64) -> f32 {
        self.at_point(n, 0.0)
    }

    /// The coefficient at actor update step `n` when the fraction `progress` of the online budget is spent.
    pub fn at_point(&self, n: u64, progress: f32) -> f32 {
        match *self {
            Self::Constant { value } => value,
            Self::Progress { from, to, start, end } => {
                if progress <= start {
                    from
                } else if progress >= end {
                    to
                } else {
                    from + (to - from) * (progress - start) / (end - start)
                }
            }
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
            Self::Progress { from, to, start, end } => Self::Progress { from: from * k, to: to * k, start, end },
        }
    }

    fn validate(&self, name: &str) -> Result<(), Error> {
        match *self {
            Self::Constant { value } if !value.is_finite() => {
                Err(invalid(name, format!("value {value} is not finite")))
            }
            Self::Linear { from, to, .. } if !from.is_finite() || !to.is_finite() => {
                Err(invalid(name, "from/to must be finite".into()))
            }
            Self::Linear { start, end, .. } if end < start => {
                Err(invalid(name, format!("end {end} is before start {start}")))
            }
            Self::Progress { from, to, .. } if !from.is_finite() || !to.is_finite() => {
                Err(invalid(name, "from/to must be finite".into()))
            }
            Self::Progress { start, end, .. } if !(0.0..=1.0).contains(&start) || !(start..=1.0).contains(&end) => {
                Err(invalid(name, format!("need 0 ≤ start {start} ≤ end {end} ≤ 1")))
            }
            _ => Ok(()),
        }
    }
}

/// [`Error::InvalidSpecialistConfig`] naming `field`.
fn invalid(field: &str, reason: String) -> Error {
    Error::InvalidSpecialistConfig { field: field.to_string(), reason }
}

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
    /// Residual actor: â = clamp(ã + b·tanh(f(s, m ⊙ ã))) with |δ| ≤ b (normalized units); `None`: the direct
    /// actor â = tanh(f(s, m ⊙ ã)) of RLT, which must learn the identity to the reference on its own.
    #[serde(default)]
    pub residual_bound: Option<f32>,
    /// The action components L_Δ penalizes (`None`: all d_a). A binary gripper channel toggles once per grasp by
    /// design, so penalizing it competes with tracking the reference at the one step that matters.
    #[serde(default)]
    pub lambda_delta_dims: Option<Vec<usize>>,
    /// TD3+BC-style Q-scale normalization: the actor's Q term is divided by the batch's mean |Q_1(s, â)|
    /// (no gradient through the scale), so λ_Q trades against λ_ref at the same scale whatever the return scale.
    #[serde(default)]
    pub q_normalize: bool,
    /// The upper-bound learner of the design table: the last [`PRIVILEGED_POSE_DIM`] values of q are the
    /// privileged target pose relative to the TCP, appended by the pipeline's env wrapper (and stripped again
    /// before the generalist), so `proprio_dim` counts them. Never a deployable specialist: it reads the
    /// simulator's state. Left out of `config.json` when false, so every other specialist's file is unchanged.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub privileged_pose: bool,
    /// [low, high] bounds of the critic's TD target y: the returns a task's reward can produce (a phase
    /// specialist's sparse exit reward of 1, then done: [0, 1]), so a target critic that extrapolates above any
    /// reachable return cannot teach the critic, and through it the actor, values no episode earns. `None` (the
    /// default, left out of `config.json`): TD3's unclipped target.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_clip: Option<[f32; 2]>,
    /// The actor's loss is taken over the batch's offline rows only; the critics still learn from every row. A
    /// diagnostic of where online data enters: cable π₁ loses validation after one online episode whether or
    /// not the actor has a Q term (BENCHMARKS §4). Left out of `config.json` when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub actor_offline_only: bool,
    /// Critic re-ranking at deployment and validation (beyond the paper; [`super::select`]): the executed chunk is
    /// the best by min(Q_1, Q_2) of this many candidates — μ, ã and μ + σ·ε_j for fixed ε_j. 0 (the default,
    /// left out of `config.json`): the actor's mean acts, as in the paper. The deployed folder then holds the
    /// critics beside the actor. Training (exploration, updates) is the same either way.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub select_candidates: usize,
    /// Per-component σ of the exploration noise (normalized units; `None`: `action_std` for every component).
    /// The gripper channel is a ±1 command that flips within 2–3 steps of the reference, so σ = 0.1 never moves
    /// a close by more than a step: a larger σ there is the only way the learner can try closing earlier,
    /// later, or re-opening. The TD target's smoothing noise keeps `action_std`. Left out of `config.json` when
    /// unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_std_dims: Option<Vec<f32>>,
    /// Per-component weights of the deviation penalty ‖â − ã‖² (`None`: 1 for every component). Moving the ±1
    /// gripper command against the reference costs λ_ref·4/(C·d_a) per step at weight 1 — more than any Q gain
    /// the critic can show — so a weight below 1 there is what lets the actor overrule the generalist's close.
    /// The logged deviation stays the unweighted one. Left out of `config.json` when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda_ref_weights: Option<Vec<f32>>,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// Width of the privileged pose a [`SpecialistConfig::privileged_pose`] learner reads (offset in cm, yaw).
pub const PRIVILEGED_POSE_DIM: usize = 4;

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
            // RLinf-style: anchored to the reference early, return-seeking later. RLinf holds for 20k of its
            // 70k updates and ramps over the rest; here the ramp is placed on the online budget itself.
            lambda_q: Schedule::Progress { from: 0.05, to: 0.45, start: 0.1, end: 0.8 },
            lambda_ref: Schedule::Progress { from: 7.0, to: 2.5, start: 0.1, end: 0.8 },
            lambda_delta: 0.0,
            critic_updates_per_actor: 2,
            seed: 0,
            residual_bound: None,
            lambda_delta_dims: None,
            q_normalize: false,
            privileged_pose: false,
            target_clip: None,
            actor_offline_only: false,
            select_candidates: 0,
            action_std_dims: None,
            lambda_ref_weights: None,
        }
    }

    /// Dimension of s = (z, q).
    pub fn state_dim(&self) -> usize {
        self.latent_dim + self.proprio_dim
    }

    /// σ of the exploration noise of action component `i` (`action_std_dims`, else `action_std`).
    pub fn exploration_std(&self, i: usize) -> f32 {
        self.action_std_dims.as_ref().and_then(|v| v.get(i).copied()).unwrap_or(self.action_std)
    }

    /// C · d_a, the flattened chunk width.
    pub fn chunk_dim(&self) -> usize {
        self.chunk_len * self.action_dim
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), Error> {
        let bad = |f: &str, why: String| Err(invalid(f, why));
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
        if self.privileged_pose && self.proprio_dim < PRIVILEGED_POSE_DIM {
            return bad(
                "privileged_pose",
                format!("needs the {PRIVILEGED_POSE_DIM} pose values inside proprio_dim {}", self.proprio_dim),
            );
        }
        if self.state_dim() == 0 {
            return bad("latent_dim/proprio_dim", "the state s = (z, q) is empty".into());
        }
        if self.actor_hidden.contains(&0) || self.critic_hidden.contains(&0) {
            return bad("actor_hidden/critic_hidden", "a hidden width is 0".into());
        }
        // Upper bounds: the networks and the batch are allocated from these, and a config.json is a file users
        // move between machines — a typo must be this error, not an allocation abort.
        use crate::limits::{MAX_BATCH, MAX_LAYERS, MAX_WIDTH};
        for (v, f) in [
            (self.action_dim, "action_dim"),
            (self.chunk_len, "chunk_len"),
            (self.latent_dim, "latent_dim"),
            (self.proprio_dim, "proprio_dim"),
        ] {
            if v > MAX_WIDTH {
                return bad(f, format!("{v} exceeds the supported maximum {MAX_WIDTH}"));
            }
        }
        for (h, f) in [(&self.actor_hidden, "actor_hidden"), (&self.critic_hidden, "critic_hidden")] {
            if h.len() > MAX_LAYERS || h.iter().any(|&w| w > MAX_WIDTH) {
                return bad(f, format!("at most {MAX_LAYERS} layers of at most {MAX_WIDTH} units"));
            }
        }
        if self.select_candidates == 1 || self.select_candidates > MAX_BATCH {
            return bad(
                "select_candidates",
                format!(
                    "{} is not 0 (off) or 2..={MAX_BATCH} (μ, ã and the perturbations)",
                    self.select_candidates
                ),
            );
        }
        if self.batch_size > MAX_BATCH {
            return bad("batch_size", format!("{} exceeds the supported maximum {MAX_BATCH}", self.batch_size));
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
        if let Some(b) = self.residual_bound
            && !(b.is_finite() && b > 0.0 && b <= 2.0)
        {
            return bad("residual_bound", format!("{b} is not in (0, 2]"));
        }
        if let Some(dims) = &self.lambda_delta_dims {
            if dims.is_empty() {
                return bad("lambda_delta_dims", "empty (use null for all components)".into());
            }
            if let Some(d) = dims.iter().find(|&&d| d >= self.action_dim) {
                return bad("lambda_delta_dims", format!("component {d} ≥ action_dim {}", self.action_dim));
            }
        }
        for (v, f) in [(&self.action_std_dims, "action_std_dims"), (&self.lambda_ref_weights, "lambda_ref_weights")]
        {
            if let Some(v) = v {
                if v.len() != self.action_dim {
                    return bad(f, format!("{} values for action_dim {}", v.len(), self.action_dim));
                }
                if let Some(x) = v.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
                    return bad(f, format!("{x} is not a finite value ≥ 0"));
                }
            }
        }
        if self.lambda_ref_weights.as_ref().is_some_and(|w| w.iter().all(|&x| x == 0.0)) {
            return bad("lambda_ref_weights", "all 0 (set lambda_ref to 0 for no deviation penalty)".into());
        }
        if let Some([lo, hi]) = self.target_clip
            && !(lo.is_finite() && hi.is_finite() && lo < hi)
        {
            return bad("target_clip", format!("[{lo}, {hi}] is not a finite interval with low < high"));
        }
        self.lambda_q.validate("lambda_q")?;
        self.lambda_ref.validate("lambda_ref")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The field a specialist-config error names.
    fn field(e: Error) -> String {
        match e {
            Error::InvalidSpecialistConfig { field, .. } => field,
            other => panic!("not a specialist-config error: {other}"),
        }
    }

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
    fn progress_schedule_reaches_its_end_value_at_the_end_of_the_budget() {
        let s = Schedule::Progress { from: 7.0, to: 2.5, start: 0.1, end: 0.8 };
        assert_eq!(s.at_point(1_000_000, 0.0), 7.0);
        assert_eq!(s.at_point(0, 0.1), 7.0);
        assert!((s.at_point(0, 0.45) - 4.75).abs() < 1e-5);
        assert_eq!(s.at_point(0, 0.8), 2.5);
        assert_eq!(s.at_point(0, 1.0), 2.5);
        let bad = Schedule::Progress { from: 1.0, to: 0.0, start: 0.5, end: 0.2 };
        assert!(bad.validate("lambda_q").is_err());
    }

    #[test]
    fn configs_written_before_the_learner_options_still_load() {
        let c = SpecialistConfig::new(4, 3, 5, vec![-1.0; 2], vec![1.0; 2]);
        let mut v = serde_json::to_value(&c).unwrap();
        for k in ["residual_bound", "lambda_delta_dims", "q_normalize"] {
            v.as_object_mut().unwrap().remove(k);
        }
        let back: SpecialistConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back, c);
        // An ordinary specialist's config.json does not mention the privileged pose or a target clip at all.
        assert!(serde_json::to_value(&c).unwrap().get("privileged_pose").is_none());
        assert!(serde_json::to_value(&c).unwrap().get("target_clip").is_none());
        assert!(serde_json::to_value(&c).unwrap().get("select_candidates").is_none());
        let mut r = c.clone();
        r.select_candidates = 1;
        assert_eq!(field(r.validate().unwrap_err()), "select_candidates");
        r.select_candidates = 16;
        r.validate().unwrap();
        assert!(serde_json::to_value(&c).unwrap().get("action_std_dims").is_none());
        assert!(serde_json::to_value(&c).unwrap().get("lambda_ref_weights").is_none());
        let mut g = c.clone();
        assert_eq!(g.exploration_std(1), 0.1);
        g.action_std_dims = Some(vec![0.1, 0.5]);
        assert_eq!(g.exploration_std(1), 0.5);
        g.lambda_ref_weights = Some(vec![1.0, 0.1]);
        g.validate().unwrap();
        g.lambda_ref_weights = Some(vec![1.0]);
        assert_eq!(field(g.validate().unwrap_err()), "lambda_ref_weights");
        g.lambda_ref_weights = Some(vec![0.0, 0.0]);
        assert_eq!(field(g.validate().unwrap_err()), "lambda_ref_weights");
        g.lambda_ref_weights = None;
        g.action_std_dims = Some(vec![0.1, -1.0]);
        assert_eq!(field(g.validate().unwrap_err()), "action_std_dims");
        let mut t = c.clone();
        t.target_clip = Some([1.0, 0.0]);
        assert!(t.validate().unwrap_err().to_string().contains("target_clip"));
        let mut p = c.clone();
        p.privileged_pose = true;
        assert!(
            field(p.validate().unwrap_err()).starts_with("privileged_pose"),
            "q_t of 3 cannot hold 4 pose values"
        );
        p.proprio_dim = 3 + PRIVILEGED_POSE_DIM;
        p.validate().unwrap();
        assert_eq!(serde_json::to_value(&p).unwrap()["privileged_pose"], true);
        let mut bad = c;
        bad.lambda_delta_dims = Some(vec![2]);
        assert!(field(bad.validate().unwrap_err()).starts_with("lambda_delta_dims"));
    }

    #[test]
    fn defaults_validate_and_bad_fields_are_named() {
        let c = SpecialistConfig::new(4, 3, 5, vec![-1.0; 2], vec![1.0; 2]);
        c.validate().unwrap();
        let mut bad = c.clone();
        bad.tau = 0.0;
        assert!(field(bad.validate().unwrap_err()).starts_with("tau"));
        let mut bad = c.clone();
        bad.action_high = vec![1.0];
        assert_eq!(field(bad.validate().unwrap_err()), "action_low/action_high");
        let mut bad = c;
        bad.lambda_ref = Schedule::Linear { from: 1.0, to: 0.0, start: 5, end: 4 };
        assert!(field(bad.validate().unwrap_err()).starts_with("lambda_ref"));
    }
}
