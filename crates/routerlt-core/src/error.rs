//! [`ConfigError`]: an invalid configuration of the runtime, the latent window or the stabilizer, or a posterior
//! handed to the stabilizer from outside. Hand-written (`Display` + [`std::error::Error`]) because core depends on
//! serde only.

use std::fmt;

/// An invalid configuration or input of a core component: the variant says which component, [`Self::field`] the
/// field, and the message what is wrong with it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ConfigError {
    /// A [`RuntimeConfig`](crate::RuntimeConfig) field, or a window or η field checked through the runtime.
    Runtime {
        /// The field.
        field: &'static str,
        /// What is wrong, naming the field.
        message: String,
    },
    /// The latent window's W, Δ, Δ_r or d_z.
    Window {
        /// The field.
        field: &'static str,
        /// What is wrong, naming the field.
        message: String,
    },
    /// The stabilizer's η ([`StabilizerParams`](crate::StabilizerParams)) or its bank size.
    Stabilizer {
        /// The field.
        field: &'static str,
        /// What is wrong, naming the field.
        message: String,
    },
    /// A posterior given to [`Stabilizer::check_posterior`](crate::Stabilizer::check_posterior): its length, or a
    /// value that is not a probability.
    Posterior {
        /// What is wrong.
        message: String,
    },
}

impl ConfigError {
    /// The field that is wrong (`"posterior"` for a posterior).
    pub fn field(&self) -> &'static str {
        match self {
            Self::Runtime { field, .. } | Self::Window { field, .. } | Self::Stabilizer { field, .. } => field,
            Self::Posterior { .. } => "posterior",
        }
    }

    /// What is wrong, without the component prefix of [`Display`](fmt::Display).
    pub fn message(&self) -> &str {
        match self {
            Self::Runtime { message, .. }
            | Self::Window { message, .. }
            | Self::Stabilizer { message, .. }
            | Self::Posterior { message } => message,
        }
    }

    /// The same error reported as a runtime-config error (a window or η checked by [`RuntimeConfig::validate`](
    /// crate::RuntimeConfig::validate) or [`Runtime::new`](crate::Runtime::new)).
    pub(crate) fn in_runtime(self) -> Self {
        match self {
            Self::Window { field, message } | Self::Stabilizer { field, message } => {
                Self::Runtime { field, message }
            }
            other => other,
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Runtime { message, .. } => write!(f, "invalid runtime config: {message}"),
            Self::Window { message, .. } => write!(f, "invalid latent window: {message}"),
            Self::Stabilizer { message, .. } => write!(f, "invalid stabilizer parameters: {message}"),
            Self::Posterior { message } => f.write_str(message),
        }
    }
}

impl std::error::Error for ConfigError {}
