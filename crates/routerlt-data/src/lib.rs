//! # routerlt-data — episodes, routing datasets and crash-safe files
//!
//! * [`atomic`]: temp-file + fsync + rename writes for files and whole directories (used by every crate that
//!   writes checkpoints, datasets or reports).
#![warn(missing_docs)]

pub mod atomic;

pub use atomic::{AtomicDir, Existing, write_atomic, write_atomic_with, write_dir_atomic};
