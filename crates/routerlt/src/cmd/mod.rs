//! One module per subcommand. Each exposes `Args` (or a `Cmd` enum for groups) and `run`.

pub mod analyze;
pub mod audit;
pub mod bench;
pub mod bench_pendulum;
pub mod collect;
pub mod demo;
pub mod demos;
pub mod env;
pub mod eval;
pub mod replay;
pub mod reproduce;
pub mod stabilize;
pub mod train;
pub mod train_encoder;
pub mod train_router;
pub mod train_specialist;
pub mod train_vla;

use std::fmt;

/// Bad user input (a malformed file, an invalid parameter): reported with exit code 2.
#[derive(Debug)]
pub struct UsageError(pub String);

impl fmt::Display for UsageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UsageError {}

/// Return a [`UsageError`] (exit code 2) from a command.
#[macro_export]
macro_rules! usage_bail {
    ($($arg:tt)*) => { return Err(anyhow::Error::new($crate::cmd::UsageError(format!($($arg)*)))) };
}
