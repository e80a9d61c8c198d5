//! The one error type of this crate: every variant names the file (and, where it applies, the column or field).

use std::path::{Path, PathBuf};

/// A dataset could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// An OS-level read/write failed.
    #[error("{}{source}", path_prefix(.path))]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A parquet file could not be written or decoded.
    #[error("{path}: parquet: {source}")]
    Parquet {
        /// The parquet file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: parquet::errors::ParquetError,
    },
    /// A JSON file could not be parsed or is missing a field.
    #[error("{path}: {source}")]
    Json {
        /// The JSON file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },
    /// The file is well-formed but uses a feature this crate does not read (videos, v2.x layout, JPEG images…).
    #[error("{path}: unsupported: {what}")]
    Unsupported {
        /// The file that declares the unsupported feature.
        path: PathBuf,
        /// What is unsupported, and what to do about it.
        what: String,
    },
    /// The file parses but its content is inconsistent (wrong column type, missing column, bad index ranges…).
    #[error("{path}: invalid: {what}")]
    Invalid {
        /// The offending file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// A caller passed something the writer cannot record (wrong action length, image size mismatch…).
    #[error("bad input: {0}")]
    BadInput(String),
    /// A thread decoding a dataset's images panicked: a fault of this crate, not of the caller's input.
    #[error("an image decoding thread panicked")]
    DecoderPanicked,
}

impl DataError {
    pub(crate) fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Self::Io { path: path.as_ref().to_path_buf(), source }
    }
    pub(crate) fn parquet(path: impl AsRef<Path>, source: parquet::errors::ParquetError) -> Self {
        Self::Parquet { path: path.as_ref().to_path_buf(), source }
    }
    pub(crate) fn json(path: impl AsRef<Path>, source: serde_json::Error) -> Self {
        Self::Json { path: path.as_ref().to_path_buf(), source }
    }
    pub(crate) fn invalid(path: impl AsRef<Path>, what: impl Into<String>) -> Self {
        Self::Invalid { path: path.as_ref().to_path_buf(), what: what.into() }
    }
    pub(crate) fn unsupported(path: impl AsRef<Path>, what: impl Into<String>) -> Self {
        Self::Unsupported { path: path.as_ref().to_path_buf(), what: what.into() }
    }
}

impl From<std::io::Error> for DataError {
    fn from(source: std::io::Error) -> Self {
        // io errors from `atomic` already carry the path in their message.
        Self::Io { path: PathBuf::new(), source }
    }
}

fn path_prefix(path: &Path) -> String {
    if path.as_os_str().is_empty() { String::new() } else { format!("{}: ", path.display()) }
}

/// Result alias of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
