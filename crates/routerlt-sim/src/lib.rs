//! # routerlt-sim — the embedded benchmark
//!
//! Pure-Rust analogues of the paper's two experiments (§V) plus a known-answer control task, all behind
//! [`routerlt_core::Env`]:
//!
//! - `pick-place` — LIBERO-Object analogue: a parallel-jaw gripper picks one of several grocery objects and places
//!   it in a basket (rapier3d, mm-scale contacts, physical friction grasp).
//! - `cable-insertion` — Trossen analogue: pick a connector, carry it to a fixture, seat it in a port with 1 mm
//!   clearance, retract.
//! - `pendulum` — gymnasium `Pendulum-v1`, exactly.
//!
//! Every env also carries a privileged scripted expert ([`SimEnv::expert_action`]) used to record demonstrations.
//!
//! ## Manipulation conventions (pick-place, cable-insertion)
//! - World in metres, z up, table top at z = 0; rapier `length_unit` 0.01, Coulomb friction, 240 Hz physics,
//!   12 substeps per 20 Hz control step (see [`world`]).
//! - Action (7-D, each in [−1, 1]): Δpos (3) × 1 cm per step, Δrot (3, world-frame axis-angle) × 0.1 rad per
//!   step, gripper (1): −1 fully open … +1 fully closed (squeezing at the finger force limit). Out-of-range
//!   components are **clamped** and reported in `StepInfo::action_clamped`; a wrong length or a NaN/Inf is an
//!   `EnvError`. The palm follows the commanded pose through a force-limited Cartesian impedance and the fingers
//!   are dynamic bodies on prismatic force motors ([`gripper`]): grasps hold by friction only.
//! - Proprio (8-D): TCP position (3), axis-angle of the palm rotation (3, zero = pointing down), finger
//!   half-openings (2, m).
//! - Cameras: `agentview` (fixed) and `wrist` (on the palm), RGB, `SimConfig::image_size` square, drawn by a small
//!   deterministic rasterizer ([`render`]).
//! - Reward: 1 on the success step, else 0; terminated on success or when the target leaves the table;
//!   truncated at the 300-step horizon.
#![warn(missing_docs)]

pub mod cable;
pub mod gripper;
pub mod manip;
pub mod pendulum;
pub mod pick_place;
pub mod render;
pub mod world;

use routerlt_core::{ControllerId, Env, Observation, StepInfo};

/// Revision of the benchmark's scenes and scripted experts. Bump it whenever a change alters what an episode of a
/// given seed shows or what the expert does in it: cached pipeline stages are keyed by it, so demonstrations
/// recorded by an older expert are never reused. 2: pick-place's expert turns to a grasp-yaw branch fixed at reset,
/// and its table is light grey. 3: a held item lowered into the basket is in the place phase, not pickup. 4:
/// cable-insertion perturbs one nominal layout instead of drawing the connector and port anywhere, and its gripper
/// opens to 27.5 mm instead of 25 (pick-place's episodes are unchanged).
pub const BENCHMARK_REVISION: u32 = 4;

/// The env names [`make_env`] accepts: every [`Task`]'s name.
pub const TASKS: &[&str] = &["pick-place", "cable-insertion", "pendulum"];

/// An embedded task, named as DESIGN names it (`pick-place`, `cable-insertion`, `pendulum`) on the command line,
/// in configurations and in reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// The LIBERO-Object analogue (Table II).
    PickPlace,
    /// The Trossen cable-insertion analogue (Fig. 3).
    CableInsertion,
    /// Gymnasium's Pendulum-v1, the learner's known answer.
    Pendulum,
}

impl Task {
    /// Every task, in [`TASKS`] order.
    pub const ALL: [Task; 3] = [Task::PickPlace, Task::CableInsertion, Task::Pendulum];

    /// The task's name.
    pub fn name(self) -> &'static str {
        match self {
            Task::PickPlace => "pick-place",
            Task::CableInsertion => "cable-insertion",
            Task::Pendulum => "pendulum",
        }
    }

    /// Whether the task is one of the paper's two manipulation experiments (the gripper of [`EMBODIMENT`], phases,
    /// a scripted expert worth demonstrating); the pendulum is not.
    pub fn is_manipulation(self) -> bool {
        self != Task::Pendulum
    }

    /// Build the task's env.
    pub fn make_env(self, cfg: &SimConfig) -> Result<Box<dyn SimEnv>, SimError> {
        cfg.check()?;
        Ok(match self {
            Task::Pendulum => Box::new(pendulum::Pendulum::new(cfg)),
            Task::PickPlace => Box::new(pick_place::PickPlace::new(cfg)),
            Task::CableInsertion => Box::new(cable::CableInsertion::new(cfg)),
        })
    }

    /// The privileged target pose relative to the TCP ([`pick_place::pose_error`]) where the task exposes it in
    /// `info.state` (pick-place; `None` elsewhere): the input the specialist design table's upper-bound row appends
    /// to q_t.
    pub fn pose_error(self, info: &StepInfo) -> Option<[f32; pick_place::POSE_ERROR_DIM]> {
        if !self.exposes_pose() {
            return None;
        }
        info.state.as_deref().and_then(pick_place::pose_error)
    }

    /// Whether [`Task::pose_error`] can be read from this task's `info.state` (pick-place only).
    pub fn exposes_pose(self) -> bool {
        self == Task::PickPlace
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Task {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, SimError> {
        Task::ALL.into_iter().find(|t| t.name() == s).ok_or_else(|| SimError::UnknownEnv(s.to_string()))
    }
}

/// The embodiment pick-place and cable-insertion share: a free-floating parallel-jaw gripper with the 7-D action,
/// 8-D proprio and two cameras of [`manip`], at 20 Hz. Datasets name it as their LeRobot `robot_type`, so that
/// LeRobot's tools (which merge only datasets of one `robot_type`) can merge a pick-place and a cable dataset.
/// (The fingers' opening is sized per task, as one robot would change fingertips; the interface is the same.)
pub const EMBODIMENT: &str = "routerlt-gripper";

/// The manipulation tasks of [`EMBODIMENT`].
pub const EMBODIMENT_TASKS: [&str; 2] = ["pick-place", "cable-insertion"];

/// The privileged phases of every task of [`EMBODIMENT`], in one order. A dataset stores a frame's phase as an
/// index into this list (not into its own task's `EnvSpec::phase_names`), so the `privileged_phase` feature has
/// one schema across tasks and datasets of different tasks merge. Each task uses a subset:
/// pick-place `approach, pickup, transport, place` (0, 1, 2, 3); cable-insertion `approach, pickup, transport,
/// insertion, retract` (0, 1, 2, 4, 5). New phases of a new task are appended, never inserted, so recorded
/// indices keep their meaning.
pub const PHASE_VOCABULARY: [&str; 6] = ["approach", "pickup", "transport", "place", "insertion", "retract"];

/// Configuration shared by the embedded envs.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    /// Camera width and height in pixels (both cameras are square). Default 64.
    pub image_size: u32,
    /// σ of the scripted expert's Gaussian action noise, in normalized action units. Default 0.
    pub expert_noise: f32,
    /// Whether `step`/`reset` render the cameras. `false` leaves [`Observation::images`] empty, for physics-only
    /// benchmarks and state-based tests. Default `true`.
    pub render: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self { image_size: 64, expert_noise: 0.0, render: true }
    }
}

impl SimConfig {
    /// Refuse a size or noise no env can use (an image side beyond 1024 px would allocate without bound).
    pub fn check(&self) -> Result<(), SimError> {
        if self.image_size == 0 || self.image_size > 1024 {
            return Err(SimError::BadConfig(format!("image_size must be in 1..=1024, got {}", self.image_size)));
        }
        if !self.expert_noise.is_finite() || self.expert_noise < 0.0 {
            return Err(SimError::BadConfig(format!(
                "expert_noise must be finite and ≥ 0, got {}",
                self.expert_noise
            )));
        }
        Ok(())
    }
}

/// Why an env could not be built.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum SimError {
    /// The name is not one of [`TASKS`].
    #[error("unknown env {0:?}; known envs: {known}", known = TASKS.join(", "))]
    UnknownEnv(String),
    /// A configuration field is out of range.
    #[error("bad sim config: {0}")]
    BadConfig(String),
}

/// An embedded env with a privileged scripted expert.
pub trait SimEnv: Env + Send {
    /// The scripted expert's action for the current state: reads privileged simulator state, is smooth over time
    /// (saturated proportional control, so it chunks well) and adds white Gaussian noise of
    /// σ = [`SimConfig::expert_noise`] per component and step (seeded from the episode seed), then clamps.
    fn expert_action(&mut self) -> Vec<f32>;

    /// DART-style demonstration step: `(label, executed)` — the expert's noise-free action as the label and the
    /// noisy one to execute. Executing the noise makes the demonstrations visit perturbed states; labelling the
    /// clean action shows the expert's correction from them instead of the noise. Envs whose expert has no
    /// separate clean action return the noisy one twice.
    fn expert_action_pair(&mut self) -> (Vec<f32>, Vec<f32>) {
        let a = self.expert_action();
        (a.clone(), a)
    }
}

/// Build an embedded env by name (one of [`TASKS`]).
pub fn make_env(name: &str, cfg: &SimConfig) -> Result<Box<dyn SimEnv>, SimError> {
    // The configuration is checked before the name, as it always was: a bad size is reported whatever the env.
    cfg.check()?;
    name.parse::<Task>()?.make_env(cfg)
}

/// Cable-insertion oracle — the paper's scripted end-effector-height rule: which controller owns control now.
///
/// Below [`cable::PICKUP_HEIGHT`] while the connector is not yet picked → π_1; below
/// [`cable::INSERTION_HEIGHT`] while the connector is at the fixture and not yet seated → π_2; otherwise the
/// generalist. `obs.proprio[2]` is the end-effector height (m). The env's privileged phases follow the same rule,
/// so this oracle and `EnvSpec::controller_of_phase(info.privileged_phase)` agree.
pub fn height_rule_controller(obs: &Observation, info: &StepInfo) -> ControllerId {
    let Some(&z) = obs.proprio.get(2) else { return ControllerId::GENERALIST };
    let z = z as f64;
    if info.stages.inserted {
        ControllerId::GENERALIST
    } else if !info.stages.picked && !info.stages.at_fixture && z < cable::PICKUP_HEIGHT {
        ControllerId::specialist(0)
    } else if info.stages.at_fixture && !info.stages.inserted && z < cable::INSERTION_HEIGHT {
        ControllerId::specialist(1)
    } else {
        ControllerId::GENERALIST
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The names round-trip through `FromStr`/`Display` and serde, match [`TASKS`] and each env's own spec name;
    /// an unknown name is an error naming the known ones.
    #[test]
    fn tasks_are_named_as_design_names_them() {
        let cfg = SimConfig { image_size: 8, ..Default::default() };
        for (t, name) in Task::ALL.into_iter().zip(TASKS) {
            assert_eq!(t.to_string(), *name);
            assert_eq!(name.parse::<Task>().unwrap(), t);
            assert_eq!(serde_json::to_string(&t).unwrap(), format!("\"{name}\""));
            assert_eq!(serde_json::from_str::<Task>(&format!("\"{name}\"")).unwrap(), t);
            assert_eq!(t.make_env(&cfg).unwrap().spec().name, *name);
        }
        let e = "pick_place".parse::<Task>().unwrap_err().to_string();
        assert!(e.contains("pick_place") && e.contains("cable-insertion"), "{e}");
        assert!(Task::PickPlace.is_manipulation() && !Task::Pendulum.is_manipulation());
    }

    /// What a dataset's `robot_type` and `privileged_phase` schema promise: the tasks of the embodiment have one
    /// interface, and every phase of each is in the shared vocabulary, in the task's own temporal order.
    #[test]
    fn embodiment_tasks_share_the_interface_and_the_phase_vocabulary() {
        let cfg = SimConfig { image_size: 8, ..Default::default() };
        let specs: Vec<_> = EMBODIMENT_TASKS.iter().map(|t| make_env(t, &cfg).unwrap().spec().clone()).collect();
        for s in &specs {
            let (a, b) = (&specs[0], s);
            assert_eq!(
                (a.action_dim, &a.action_low, &a.action_high, a.proprio_dim, &a.cameras, a.control_hz),
                (b.action_dim, &b.action_low, &b.action_high, b.proprio_dim, &b.cameras, b.control_hz),
                "{} differs from {}",
                b.name,
                a.name
            );
            let idx: Vec<usize> = s
                .phase_names
                .iter()
                .map(|p| {
                    PHASE_VOCABULARY.iter().position(|v| v == p).unwrap_or_else(|| panic!("{} phase {p}", s.name))
                })
                .collect();
            assert!(idx.windows(2).all(|w| w[0] < w[1]), "{}: {idx:?}", s.name);
        }
        let used: std::collections::BTreeSet<&str> =
            specs.iter().flat_map(|s| s.phase_names.iter().map(String::as_str)).collect();
        assert_eq!(used.len(), PHASE_VOCABULARY.len(), "a vocabulary phase no task uses");
    }
}
