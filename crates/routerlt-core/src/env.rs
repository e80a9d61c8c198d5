//! The environment contract: gymnasium-shaped `reset`/`step` with typed observations.
//!
//! The embedded rapier benchmark, a remote LIBERO scene and a real robot all implement [`Env`], so the runtime,
//! the trainers and the evaluators never know which one they drive. Privileged quantities (the phase label, the
//! stage flags, the simulator state) travel in [`StepInfo`], which only oracles, labelling and metrics may read:
//! a deploy-time [`crate::PhaseSelector`] gets the observation, not the info.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;

/// One RGB camera frame, row-major height × width × 3 (HWC), `u8`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image {
    /// Camera name as in [`CameraSpec::name`] (e.g. `"agentview"`, `"wrist"`).
    pub name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height * width * 3` bytes, HWC.
    pub rgb: Vec<u8>,
}

impl Image {
    /// A black frame of the given size.
    pub fn black(name: impl Into<String>, width: u32, height: u32) -> Self {
        Self { name: name.into(), width, height, rgb: vec![0; (width * height * 3) as usize] }
    }
}

/// What the policy sees at control step `t`: I_t (cameras), q_t (proprioception) and ℓ (the instruction).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Control step index within the episode (0 at reset).
    pub t: u64,
    /// Camera frames, in the order of [`EnvSpec::cameras`].
    pub images: Vec<Image>,
    /// q_t: proprioceptive state, [`EnvSpec::proprio_dim`] values.
    pub proprio: Vec<f32>,
    /// ℓ: the language instruction of this episode.
    pub instruction: String,
}

/// Stage flags of a manipulation episode (privileged; metrics and labelling only).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageFlags {
    /// The target object/connector is lifted and held.
    pub picked: bool,
    /// The connector has arrived at the fixture (cable-insertion only).
    pub at_fixture: bool,
    /// The connector is seated in the port (cable-insertion only).
    pub inserted: bool,
    /// The task is complete.
    pub success: bool,
}

impl StageFlags {
    /// Component-wise OR: a stage once reached stays reached for episode-level accounting.
    pub fn union(self, other: Self) -> Self {
        Self {
            picked: self.picked || other.picked,
            at_fixture: self.at_fixture || other.at_fixture,
            inserted: self.inserted || other.inserted,
            success: self.success || other.success,
        }
    }
}

/// Privileged side information returned with every step (and by reset).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepInfo {
    /// y_t: index into [`EnvSpec::phase_names`] of the privileged phase at this step, if the env defines phases.
    pub privileged_phase: Option<u32>,
    /// Stage flags as of this step.
    pub stages: StageFlags,
    /// Low-dimensional simulator state where the env exposes it (pendulum: `[th, thdot]`).
    pub state: Option<Vec<f64>>,
    /// Set when the env clamped an out-of-range action component before applying it.
    pub action_clamped: bool,
}

/// Result of [`Env::step`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// o_{t+1}.
    pub observation: Observation,
    /// r_t.
    pub reward: f32,
    /// The episode ended by reaching a terminal state (success or an unrecoverable failure).
    pub terminated: bool,
    /// The episode ended by the time limit.
    pub truncated: bool,
    /// Privileged information about o_{t+1}.
    pub info: StepInfo,
}

/// A camera of the env.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Camera name (`"agentview"`, `"wrist"`).
    pub name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

/// Static description of an env: spaces, cameras, phases, rate, horizon.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Env name (`"pick-place"`, `"cable-insertion"`, `"pendulum"`, `"libero:..."`).
    pub name: String,
    /// d_a, the action dimension.
    pub action_dim: usize,
    /// Lower action bound per component.
    pub action_low: Vec<f32>,
    /// Upper action bound per component.
    pub action_high: Vec<f32>,
    /// Dimension of q_t.
    pub proprio_dim: usize,
    /// Cameras, in observation order.
    pub cameras: Vec<CameraSpec>,
    /// 𝒦: privileged phase names in temporal order (empty if the env has none).
    pub phase_names: Vec<String>,
    /// Names of the phases that are precision-critical, each owned by one specialist, in specialist order
    /// (π_1 owns `critical_phases[0]`, …). Together with `phase_names` this defines g: 𝒦 → 𝒞.
    pub critical_phases: Vec<String>,
    /// Control rate in Hz.
    pub control_hz: f32,
    /// Episode horizon in control steps (truncation).
    pub max_steps: u32,
}

impl EnvSpec {
    /// g(y): the controller that owns privileged phase `phase` (0 = the generalist).
    pub fn controller_of_phase(&self, phase: u32) -> crate::ControllerId {
        let name = self.phase_names.get(phase as usize);
        match name.and_then(|n| self.critical_phases.iter().position(|c| c == n)) {
            Some(k) => crate::ControllerId::specialist(k),
            None => crate::ControllerId::GENERALIST,
        }
    }

    /// Index of a phase by name.
    pub fn phase_index(&self, name: &str) -> Option<u32> {
        self.phase_names.iter().position(|n| n == name).map(|i| i as u32)
    }

    /// Clamp an action to the bounds in place; returns whether any component changed.
    /// Non-finite components are not handled here: callers reject them first.
    pub fn clamp_action(&self, action: &mut [f32]) -> bool {
        let mut changed = false;
        for ((a, lo), hi) in action.iter_mut().zip(&self.action_low).zip(&self.action_high) {
            let c = a.clamp(*lo, *hi);
            changed |= c != *a;
            *a = c;
        }
        changed
    }
}

/// Options for [`Env::reset`]. Typed fields for what every env understands; `extra` for env-specific keys so a
/// remote env can receive options this crate does not know.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ResetOptions {
    /// Task variant, e.g. the target object of pick-place (`"tomato sauce"`).
    pub task: Option<String>,
    /// Protocol, e.g. `"operator-aligned"` or `"autonomous"` for cable-insertion.
    pub protocol: Option<String>,
    /// Start from a standardized phase-entry state (e.g. `"pickup"`, `"insertion"`) for isolated evaluation.
    pub entry_state: Option<String>,
    /// Exact initial low-dimensional state where the env supports it (pendulum: `[th, thdot]`).
    pub init_state: Option<Vec<f64>>,
    /// Env-specific options.
    pub extra: BTreeMap<String, String>,
}

impl ResetOptions {
    /// These options for episode `i` of a run that takes the task variants `tasks` in turn (empty: unchanged), so
    /// that demonstrations, specialist practice and routing labels can cover the same items as the evaluation.
    pub fn for_episode(&self, tasks: &[String], i: u64) -> Self {
        let mut o = self.clone();
        if !tasks.is_empty() {
            o.task = Some(tasks[(i % tasks.len() as u64) as usize].clone());
        }
        o
    }
}

/// An error raised by an env: always names what was wrong, never panics.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum EnvError {
    /// The action has the wrong number of components.
    ActionLength {
        /// Expected d_a.
        expected: usize,
        /// Received length.
        got: usize,
    },
    /// An action component is NaN or infinite.
    NonFiniteAction {
        /// Index of the first offending component.
        index: usize,
    },
    /// `step` was called before `reset` or after the episode ended.
    NotRunning,
    /// An option is unknown or malformed.
    BadOption(String),
    /// The env (e.g. a remote server) failed.
    Backend(String),
}

impl fmt::Display for EnvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ActionLength { expected, got } => {
                write!(f, "action has {got} components, the env expects {expected}")
            }
            Self::NonFiniteAction { index } => write!(f, "action component {index} is not finite"),
            Self::NotRunning => write!(f, "step called before reset or after the episode ended"),
            Self::BadOption(s) => write!(f, "bad reset option: {s}"),
            Self::Backend(s) => write!(f, "env backend failed: {s}"),
        }
    }
}

impl std::error::Error for EnvError {}

/// Validate an action against a spec: length and finiteness. Out-of-range values are *not* an error (they are
/// clamped by the env and reported via [`StepInfo::action_clamped`]).
pub fn check_action(spec: &EnvSpec, action: &[f32]) -> Result<(), EnvError> {
    if action.len() != spec.action_dim {
        return Err(EnvError::ActionLength { expected: spec.action_dim, got: action.len() });
    }
    if let Some(index) = action.iter().position(|a| !a.is_finite()) {
        return Err(EnvError::NonFiniteAction { index });
    }
    Ok(())
}

/// A gymnasium-shaped environment.
pub trait Env {
    /// Spaces, cameras, phases and timing.
    fn spec(&self) -> &EnvSpec;
    /// Start an episode. Same `seed` and options → bitwise-identical episode for the same actions.
    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError>;
    /// Apply `action` (length d_a; out-of-range components are clamped, non-finite ones rejected).
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError>;
}

/// A boxed env is an env, so a `Box<dyn Env + Send>` goes wherever an `E: Env` does without a forwarding
/// newtype.
impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: u64, options: &ResetOptions) -> Result<(Observation, StepInfo), EnvError> {
        (**self).reset(seed, options)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        (**self).step(action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn for_episode_takes_the_tasks_in_turn_and_keeps_the_rest() {
        let base = ResetOptions { protocol: Some("autonomous".into()), ..Default::default() };
        let tasks: Vec<String> = vec!["butter".into(), "milk".into(), "ketchup".into()];
        let got: Vec<Option<String>> = (0..5).map(|i| base.for_episode(&tasks, i).task).collect();
        let want = ["butter", "milk", "ketchup", "butter", "milk"].map(|t| Some(t.to_string()));
        assert_eq!(got, want);
        assert_eq!(base.for_episode(&tasks, 4).protocol.as_deref(), Some("autonomous"));
        let fixed = ResetOptions { task: Some("milk".into()), ..Default::default() };
        assert_eq!(fixed.for_episode(&[], 7), fixed, "no tasks: unchanged");
    }
}
