//! Episodes in the LeRobotDataset v3.0 layout, so demonstrations open in LeRobot's tools and a team can bring
//! its own recorded demos:
//!
//! ```text
//! meta/info.json                           schema, fps, totals, path templates (codebase_version "v3.0")
//! meta/stats.json                          per-feature min/max/mean/std/count/q01…q99
//! meta/tasks.parquet                       task string → task_index
//! meta/episodes/chunk-000/file-000.parquet one row per episode: ranges, data file, per-feature stats
//! data/chunk-XXX/file-YYY.parquet          one row per frame
//! ```
//!
//! Images are stored inside the data files as PNG (`dtype "image"`, `struct {bytes, path}`), never as video.

pub mod columns;
pub mod image;
pub mod info;
pub mod reader;
pub mod stats;
pub mod writer;

pub use info::{Feature, Info};
pub use reader::{EpisodeFrames, EpisodeMeta, LeRobotDataset};
pub use stats::{FeatureStats, StatKind};
pub use writer::{DatasetConfig, DatasetSummary, DatasetWriter, EpisodeRecord, FrameRecord};

#[cfg(test)]
mod reference_tests;
#[cfg(test)]
pub(crate) mod tests;
