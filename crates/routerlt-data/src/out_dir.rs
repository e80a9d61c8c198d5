//! Output folders: a command never deletes or replaces anything it did not create.
//!
//! Every command that writes a folder (`demos --out`, `train vla --out`, `train encoder --out`, `train router`'s
//! `RUN/router`) asks [`check_out_dir`] first, before any work. What it may do with the path:
//!
//! | the path | without force | with force |
//! |---|---|---|
//! | absent | write it | write it |
//! | an empty folder | replace it | replace it |
//! | a folder holding an artifact of the same kind | refused ([`OutDirError::NeedsForce`]) | replace it |
//! | any other folder (a run directory, another kind of artifact, a user's files) | refused | refused |
//! | a plain file, a symbolic link, something else | refused | refused |
//!
//! The writes themselves stay atomic ([`crate::atomic`], `checkpoint::save`): a refused path is never touched, and
//! an accepted one is replaced only once the new artifact is complete.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

/// How to recognise the artifact a command writes.
#[derive(Clone, Copy)]
pub enum Shape<'a> {
    /// A LeRobotDataset: `meta/info.json` is a file.
    Dataset,
    /// A checkpoint folder: `config.json` is an envelope `{"kind": kind, "format_version", "config"}`,
    /// `model.safetensors` is a file, and `config` (when given) accepts the envelope's `config` object — the
    /// model's own configuration.
    Checkpoint {
        /// The envelope's `kind` (`vla`, `encoder`, `router`, …).
        kind: &'a str,
        /// Whether the envelope's `config` is this model's configuration (e.g. it deserializes as the config type).
        config: Option<&'a dyn Fn(&serde_json::Value) -> bool>,
    },
    /// Whatever the predicate accepts (a non-empty folder): for artifacts with more than one form, e.g. a router
    /// folder that is a checkpoint or the pipeline's note that none could be trained ([`holds`] tests the others).
    Custom(&'a dyn Fn(&Path) -> bool),
}

/// The artifact a command writes: its shape, and how to name it in messages (`"a VLA checkpoint"`).
#[derive(Clone, Copy)]
pub struct Expected<'a> {
    /// In words, with the article: `"a VLA checkpoint (config.json + model.safetensors)"`.
    pub what: &'a str,
    /// How to recognise it.
    pub shape: Shape<'a>,
    /// The command's overwrite flag, named in the message when it is missing (`"--force"`).
    pub flag: &'a str,
}

/// What the output path holds, when the command may write it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutDir {
    /// Nothing: the command creates it.
    Absent,
    /// An empty folder: nothing to lose, the command replaces it.
    Empty,
    /// An artifact of the same kind, and force was given: the command replaces it.
    SameKind,
}

impl OutDir {
    /// Whether the folder exists and will be replaced (what [`crate::Existing`] the atomic write needs).
    pub fn existing(self) -> crate::Existing {
        match self {
            Self::Absent => crate::Existing::Fail,
            Self::Empty | Self::SameKind => crate::Existing::Replace,
        }
    }
}

/// Why an output path is refused. Every variant names the path and what was found there.
#[derive(Debug, thiserror::Error)]
pub enum OutDirError {
    /// The path is a plain file (or a link, a socket…), not a folder.
    #[error("{}: is {found}, not a folder; refusing to write {what} over it (nothing was changed)", path.display())]
    NotAFolder {
        /// The path.
        path: PathBuf,
        /// What it is (`"a plain file (12 bytes)"`, `"a symbolic link to ../vla"`).
        found: String,
        /// What the command writes.
        what: String,
    },
    /// A folder holding something other than the command's artifact.
    #[error(
        "{}: holds {found}, which is not {what}; refusing to replace it, even with a force flag (nothing was \
         changed; choose a new or empty folder)",
        path.display()
    )]
    Foreign {
        /// The path.
        path: PathBuf,
        /// What it holds.
        found: String,
        /// What the command writes.
        what: String,
    },
    /// A folder holding an artifact of the same kind, and no force flag.
    #[error("{}: already holds {what}; pass {flag} to replace it (nothing was changed)", path.display())]
    NeedsForce {
        /// The path.
        path: PathBuf,
        /// What it holds (the command's kind of artifact).
        what: String,
        /// The flag that allows the replacement.
        flag: String,
    },
    /// The path could not be inspected.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: io::Error,
    },
}

/// Decide whether a command that writes `expected` may write `path` (see the module docs for the table).
pub fn check_out_dir(path: &Path, expected: &Expected<'_>, force: bool) -> Result<OutDir, OutDirError> {
    let io_err = |source| OutDirError::Io { path: path.to_path_buf(), source };
    let meta = match fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(OutDir::Absent),
        Err(e) => return Err(io_err(e)),
    };
    let what = expected.what.to_string();
    let ft = meta.file_type();
    if ft.is_symlink() {
        let target = fs::read_link(path).map(|t| t.display().to_string()).unwrap_or_else(|_| "?".into());
        return Err(OutDirError::NotAFolder {
            path: path.to_path_buf(),
            found: format!("a symbolic link to {target}"),
            what,
        });
    }
    if !ft.is_dir() {
        let found =
            if ft.is_file() { format!("a plain file ({} bytes)", meta.len()) } else { "not a folder".into() };
        return Err(OutDirError::NotAFolder { path: path.to_path_buf(), found, what });
    }
    let entries = list(path).map_err(io_err)?;
    if entries.is_empty() {
        return Ok(OutDir::Empty);
    }
    if holds(path, &expected.shape) {
        return if force {
            Ok(OutDir::SameKind)
        } else {
            Err(OutDirError::NeedsForce { path: path.to_path_buf(), what, flag: expected.flag.to_string() })
        };
    }
    Err(OutDirError::Foreign { path: path.to_path_buf(), found: describe(path, &entries), what })
}

/// The folder's entries, sorted, folders with a trailing `/`.
fn list(path: &Path) -> io::Result<Vec<String>> {
    let mut out = Vec::new();
    for e in fs::read_dir(path)? {
        let e = e?;
        let mut name = e.file_name().to_string_lossy().into_owned();
        if e.file_type().is_ok_and(|t| t.is_dir()) {
            name.push('/');
        }
        out.push(name);
    }
    out.sort();
    Ok(out)
}

/// Whether the folder `path` holds an artifact of `shape`.
pub fn holds(path: &Path, shape: &Shape<'_>) -> bool {
    match shape {
        Shape::Custom(test) => test(path),
        Shape::Dataset => path.join("meta").join("info.json").is_file(),
        Shape::Checkpoint { kind, config } => {
            let Some(envelope) = envelope(path) else { return false };
            envelope.get("kind").and_then(serde_json::Value::as_str) == Some(*kind)
                && path.join("model.safetensors").is_file()
                && config.is_none_or(|ok| envelope.get("config").is_some_and(ok))
        }
    }
}

/// `config.json` of a checkpoint folder, if it parses as a JSON object (at most 16 MiB are read).
fn envelope(path: &Path) -> Option<serde_json::Value> {
    let p = path.join("config.json");
    if fs::metadata(&p).ok()?.len() > 16 << 20 {
        return None;
    }
    let v: serde_json::Value = serde_json::from_slice(&fs::read(&p).ok()?).ok()?;
    v.is_object().then_some(v)
}

/// What a folder holds, in words: the kind of artifact if it is one, then its first entries.
fn describe(path: &Path, entries: &[String]) -> String {
    const SHOWN: usize = 8;
    let mut listing = entries.iter().take(SHOWN).cloned().collect::<Vec<_>>().join(", ");
    if entries.len() > SHOWN {
        listing.push_str(&format!(", … ({} entries)", entries.len()));
    }
    let kind = if path.join("meta").join("info.json").is_file() {
        Some("a LeRobot dataset (meta/info.json)".to_string())
    } else {
        envelope(path).and_then(|e| e.get("kind").and_then(serde_json::Value::as_str).map(String::from)).map(|k| {
            let weights = if path.join("model.safetensors").is_file() { "" } else { " without model.safetensors" };
            format!("a checkpoint of kind `{k}`{weights}")
        })
    };
    match kind {
        Some(k) => format!("{k}: {listing}"),
        None => listing,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VLA: Expected<'static> = Expected {
        what: "a VLA checkpoint",
        shape: Shape::Checkpoint { kind: "vla", config: None },
        flag: "--force",
    };
    const DATASET: Expected<'static> = Expected { what: "a dataset", shape: Shape::Dataset, flag: "--force" };

    fn checkpoint(dir: &Path, kind: &str) {
        fs::create_dir_all(dir).unwrap();
        let env = serde_json::json!({"kind": kind, "format_version": 1, "config": {"d": 1}});
        fs::write(dir.join("config.json"), env.to_string()).unwrap();
        fs::write(dir.join("model.safetensors"), b"weights").unwrap();
    }

    #[test]
    fn absent_and_empty_folders_are_written_with_or_without_force() {
        let d = tempfile::tempdir().unwrap();
        for force in [false, true] {
            assert_eq!(check_out_dir(&d.path().join("new"), &VLA, force).unwrap(), OutDir::Absent);
            assert_eq!(check_out_dir(d.path(), &VLA, force).unwrap(), OutDir::Empty);
        }
        assert_eq!(OutDir::Absent.existing(), crate::Existing::Fail);
        assert_eq!(OutDir::Empty.existing(), crate::Existing::Replace);
    }

    #[test]
    fn the_same_kind_needs_force_and_another_kind_is_refused_even_with_it() {
        let d = tempfile::tempdir().unwrap();
        let vla = d.path().join("vla");
        checkpoint(&vla, "vla");
        let e = check_out_dir(&vla, &VLA, false).unwrap_err().to_string();
        assert!(e.contains("vla") && e.contains("already holds a VLA checkpoint") && e.contains("--force"), "{e}");
        assert_eq!(check_out_dir(&vla, &VLA, true).unwrap(), OutDir::SameKind);
        let enc = d.path().join("encoder");
        checkpoint(&enc, "encoder");
        let e = check_out_dir(&enc, &VLA, true).unwrap_err().to_string();
        assert!(e.contains("a checkpoint of kind `encoder`: config.json, model.safetensors"), "{e}");
        // A VLA checkpoint whose config is not the VLA's is not one.
        let reject = |_: &serde_json::Value| false;
        let strict = Expected { shape: Shape::Checkpoint { kind: "vla", config: Some(&reject) }, ..VLA };
        assert!(matches!(check_out_dir(&vla, &strict, true), Err(OutDirError::Foreign { .. })));
        // A custom shape: a checkpoint, or a folder holding only a note.
        let note = d.path().join("note");
        fs::create_dir(&note).unwrap();
        fs::write(note.join("unavailable.json"), b"{}").unwrap();
        let either = |p: &Path| holds(p, &VLA.shape) || p.join("unavailable.json").is_file();
        let custom = Expected { shape: Shape::Custom(&either), ..VLA };
        assert_eq!(check_out_dir(&note, &custom, true).unwrap(), OutDir::SameKind);
        assert_eq!(check_out_dir(&vla, &custom, true).unwrap(), OutDir::SameKind);
        assert!(matches!(check_out_dir(&enc, &custom, true), Err(OutDirError::Foreign { .. })));
        // A dataset needs meta/info.json.
        fs::create_dir_all(d.path().join("ds/meta")).unwrap();
        fs::write(d.path().join("ds/meta/info.json"), b"{}").unwrap();
        assert_eq!(check_out_dir(&d.path().join("ds"), &DATASET, true).unwrap(), OutDir::SameKind);
        let e = check_out_dir(&vla, &DATASET, true).unwrap_err().to_string();
        assert!(e.contains("is not a dataset"), "{e}");
    }

    #[test]
    fn a_run_directory_a_file_and_a_link_are_refused_naming_what_they_hold() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("run");
        for sub in ["demos/meta", "vla", "encoder", "router"] {
            fs::create_dir_all(run.join(sub)).unwrap();
        }
        fs::write(run.join("report.json"), b"{}").unwrap();
        let e = check_out_dir(&run, &VLA, true).unwrap_err().to_string();
        assert!(e.contains("demos/, encoder/, report.json, router/, vla/"), "{e}");
        assert!(e.contains(&run.display().to_string()), "{e}");
        let file = d.path().join("notes.txt");
        fs::write(&file, b"precious").unwrap();
        let e = check_out_dir(&file, &VLA, true).unwrap_err().to_string();
        assert!(e.contains("a plain file (8 bytes)"), "{e}");
        let link = d.path().join("link");
        std::os::unix::fs::symlink("run", &link).unwrap();
        let e = check_out_dir(&link, &VLA, true).unwrap_err().to_string();
        assert!(e.contains("a symbolic link to run"), "{e}");
        let under_file = file.join("vla");
        assert!(matches!(check_out_dir(&under_file, &VLA, true), Err(OutDirError::Io { .. })));
        // Many entries are summarized.
        for i in 0..12 {
            fs::write(run.join(format!("f{i:02}")), b"").unwrap();
        }
        let e = check_out_dir(&run, &VLA, true).unwrap_err().to_string();
        assert!(e.contains("(17 entries)"), "{e}");
    }
}
