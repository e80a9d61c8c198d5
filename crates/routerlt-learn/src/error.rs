//! [`Error`]: what goes wrong in routerlt-learn outside the checkpoint files ([`crate::checkpoint::CheckpointError`]),
//! the router ([`crate::router::RouterError`]) and the specialist trainer ([`crate::specialist::TrainError`], which
//! wraps this one). Every variant names what failed: the field, the file, the episode or the step.

use std::path::PathBuf;

/// A failure of a routerlt-learn function; the variant says what kind, the message names the field, file or step.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration field is out of range or inconsistent with another field (VLA, encoder, tokenizer or chunk
    /// window configs, trainer settings); `message` names the field.
    #[error("{message}")]
    InvalidConfig {
        /// The first field the message names.
        field: String,
        /// What is wrong, naming the field.
        message: String,
    },
    /// A field of a specialist's config (`SpecialistConfig`, its schedules) is out of range or inconsistent.
    #[error("invalid specialist config: {field}: {reason}")]
    InvalidSpecialistConfig {
        /// The field (a schedule is named by its field).
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A size beyond its bound in [`crate::limits`].
    #[error("`{field}` {value} exceeds the supported maximum {max}")]
    TooLarge {
        /// The config field.
        field: String,
        /// Its value.
        value: usize,
        /// The bound.
        max: usize,
    },
    /// The model would have more than [`crate::limits::MAX_PARAMS`] parameters (counted on its lazy skeleton).
    #[error("the model would have {params} parameters, more than the supported {max}")]
    TooManyParams {
        /// The model's parameter count.
        params: usize,
        /// The bound.
        max: usize,
    },
    /// Two inputs that must agree in shape or layout do not: a tokenizer and its config, demonstrations and the
    /// model's camera layout, a prefix cache and the encoder, an encoder and its generalist, expert labels and the
    /// action width.
    #[error("{0}")]
    Mismatch(String),
    /// A demonstration is malformed (an image buffer, a frame, an episode); the message names the episode, frame
    /// or camera, and the dataset folder where one was read.
    #[error("{0}")]
    Demo(String),
    /// A dataset could not be read (the file and, where one applies, the column or field are named).
    #[error(transparent)]
    Data(#[from] routerlt_data::DataError),
    /// Training produced a non-finite loss.
    #[error("{what} diverged at step {step} (loss {loss})")]
    Diverged {
        /// Which training ("training" for the generalist, "encoder training").
        what: &'static str,
        /// The optimizer step (0-based).
        step: usize,
        /// The loss.
        loss: f32,
    },
    /// A gradient shard's thread panicked ([`crate::shard`]).
    #[error("a gradient shard panicked")]
    ShardPanicked,
    /// A file or folder could not be read, written or decoded (a specialist's training state, a dataset).
    #[error("{}: {message}", path.display())]
    File {
        /// The file or folder.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The env, the runtime or a controller failed during an episode; the message says which, and at which step.
    #[error("{0}")]
    Rollout(String),
}

impl Error {
    /// [`Error::InvalidConfig`] naming `field`.
    pub(crate) fn config(field: &str, message: impl Into<String>) -> Self {
        Self::InvalidConfig { field: field.to_string(), message: message.into() }
    }

    /// [`Error::File`] for `path`.
    pub(crate) fn file(path: &std::path::Path, message: impl std::fmt::Display) -> Self {
        Self::File { path: path.to_path_buf(), message: message.to_string() }
    }
}
