//! # Stage 3: RL specialists π_k — chunked actor–critic, offline → online
//!
//! A specialist maps (z_t, q_t, ã_t) to a C × d_a chunk â^k_t (paper eq. 1): a diagonal Gaussian with fixed σ
//! whose mean is an MLP ([`nets::Actor`]); twin LayerNorm critics ([`nets::TwinCritic`]) score s = (z, q)
//! with the flattened chunk. [`learner::Learner`] implements the updates (paper eq. 2, DESIGN §4); the
//! chunk-level transitions come from [`crate::replay`]; [`training`] is the offline → online loop of stage 3.

pub mod config;
pub mod known_answer;
pub mod learner;
pub mod nets;
pub mod offline;
pub mod online;
pub mod policy;
pub mod select;
pub mod training;

pub use config::{Schedule, SpecialistConfig};
pub use learner::{Learner, LearnerCounters, UpdateStats};
pub use policy::RlSpecialist;
pub use training::{Budget, TrainError, TrainerConfig};

/// Write `bytes` to `path` atomically (temp file, fsync, rename): the project-wide
/// [`routerlt_data::write_atomic`], re-exported where the learner's state files are written.
pub use routerlt_data::write_atomic as atomic_write;
