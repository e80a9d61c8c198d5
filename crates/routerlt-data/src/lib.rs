//! # routerlt-data — episodes, routing datasets and crash-safe files
//!
//! * [`atomic`]: temp-file + fsync + rename writes for files and whole directories (used by every crate that
//!   writes checkpoints, datasets or reports).
//! * [`lerobot`]: a writer and reader for the LeRobotDataset v3.0 layout (parquet, PNG images).
//! * [`loader`]: seeded, shuffled behaviour-cloning mini-batches with action chunks, decoded once.
//! * [`out_dir`]: whether a command may write its output folder (never replacing what it did not create).
//!
//! Routing datasets live with the router (`routerlt-learn::router::dataset`) and replay-buffer snapshots with
//! the specialist trainer; both use [`atomic`] for their files.
#![warn(missing_docs)]

pub mod atomic;
mod error;
pub mod lerobot;
pub mod loader;
pub mod out_dir;

pub use atomic::{AtomicDir, AtomicFile, Existing, FileLock, write_atomic, write_atomic_with, write_dir_atomic};
pub use error::{DataError, Result};
pub use out_dir::{Expected, OutDir, OutDirError, Shape, check_out_dir};
