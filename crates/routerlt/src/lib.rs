//! The routerlt library: the experiment pipeline behind the `routerlt` command — the typed stages of the paper's
//! four training stages, evaluation of every method through the one runtime, reports and figures. The binary
//! (`src/main.rs`) is a clap layer over it: each subcommand turns its flags into a stage's typed configuration
//! and calls the stage here, and `reproduce` chains the same stage functions.
//!
//! Errors are `anyhow` here, as in the binary: this is the application layer, whose callers report errors rather
//! than branch on them, except for [`UsageError`] (bad user input, exit code 2), which they find by downcast.
//! The libraries below it (`routerlt-core`, `-sim`, `-data`, `-learn`, `-bridge`) use thiserror enums.

pub mod pipeline;

use std::fmt;
use std::path::Path;

/// Whether a command may write its one output file `path` (`what` names the artifact in messages): absent, or
/// (with `force`) a file for which `ours` says it holds an artifact of that kind. A folder, a link or any other
/// file is refused, with or without `force` — nothing a command did not create is replaced.
pub fn check_file_out(
    path: &Path,
    force: bool,
    what: &str,
    ours: impl FnOnce(&[u8]) -> bool,
) -> anyhow::Result<()> {
    let Ok(meta) = path.symlink_metadata() else { return Ok(()) };
    let same_kind = meta.is_file() && std::fs::read(path).is_ok_and(|b| ours(&b));
    match (same_kind, force) {
        (true, true) => Ok(()),
        (true, false) => crate::usage_bail!(
            "--out {}: already holds {what}; pass --force to replace it (nothing was changed)",
            path.display()
        ),
        (false, _) => crate::usage_bail!(
            "--out {}: exists and is not {what}; refusing to replace it, even with --force (nothing was changed; \
             choose a new path)",
            path.display()
        ),
    }
}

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
    ($($arg:tt)*) => { return Err(anyhow::Error::new($crate::UsageError(format!($($arg)*)))) };
}

/// Whether a training command may write its checkpoint folder `out`: absent, an empty folder, or (with `force`) a
/// checkpoint of `kind` whose `config` parses as `C`, described to the user as `what`. Anything else is a usage
/// error naming the path and what it holds.
pub fn check_checkpoint_out<C: serde::de::DeserializeOwned>(
    out: &Path,
    force: bool,
    kind: &'static str,
    what: &'static str,
) -> anyhow::Result<routerlt_data::OutDir> {
    let is_config = |c: &serde_json::Value| serde_json::from_value::<C>(c.clone()).is_ok();
    let expected = routerlt_data::Expected {
        what,
        shape: routerlt_data::Shape::Checkpoint { kind, config: Some(&is_config) },
        flag: "--force",
    };
    match routerlt_data::check_out_dir(out, &expected, force) {
        Ok(o) => Ok(o),
        Err(e) => crate::usage_bail!("--out {e}"),
    }
}
