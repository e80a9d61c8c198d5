//! # Stage 3: RL specialists π_k — chunked actor–critic, offline → online
//!
//! A specialist maps (z_t, q_t, ã_t) to a C × d_a chunk â^k_t (paper eq. 1): a diagonal Gaussian with fixed σ
//! whose mean is an MLP ([`nets::Actor`]); twin LayerNorm critics ([`nets::TwinCritic`]) score s = (z, q)
//! with the flattened chunk. [`learner::Learner`] implements the updates (paper eq. 2, DESIGN §4); the
//! chunk-level transitions come from [`crate::replay`].

pub mod config;
pub mod known_answer;
pub mod learner;
pub mod nets;
pub mod online;
pub mod policy;

pub use config::{ConfigError, Schedule, SpecialistConfig};
pub use learner::{Learner, LearnerCounters, StateError, UpdateStats};
pub use policy::RlSpecialist;

use std::io::Write;
use std::path::Path;

/// Write `bytes` to `path` atomically: a temp file in the same directory, fsync, then rename, so a kill -9
/// leaves either the old file or the new one.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}
