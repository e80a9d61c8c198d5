//! Crash-safe writes: a file or a whole directory either appears complete under its final name or not at all.
//!
//! Checkpoints, datasets and reports are read back by later stages; a process killed mid-write must never leave a
//! file that parses as valid but is truncated. Everything here writes under a temporary name in the *same*
//! directory (so the final `rename` is atomic on POSIX filesystems), fsyncs the data, renames, then fsyncs the
//! parent directory so the rename itself survives a power loss.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Distinguishes temp names of concurrent writers inside one process (threads writing the same target).
static COUNTER: AtomicU64 = AtomicU64::new(0);

fn tmp_sibling(path: &Path, tag: &str) -> io::Result<PathBuf> {
    let name = path.file_name().ok_or_else(|| {
        io::Error::new(io::ErrorKind::InvalidInput, format!("{} has no file name", path.display()))
    })?;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let mut tmp = name.to_os_string();
    tmp.push(format!(".{tag}-{}-{n}", std::process::id()));
    Ok(path.with_file_name(tmp))
}

fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// fsync a directory so that renames/creations inside it are durable. Some platforms cannot open a directory
/// for syncing; durability of the rename is then the filesystem's business, and the write itself still succeeded.
fn sync_dir(dir: &Path) {
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

fn with_path(e: io::Error, what: &str, path: &Path) -> io::Error {
    io::Error::new(e.kind(), format!("{what} {}: {e}", path.display()))
}

/// Write `bytes` to `path` atomically: temp file in the same directory, fsync, rename over `path`, fsync the
/// directory. On error the temp file is removed and `path` is untouched (old contents, or still absent).
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> io::Result<()> {
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// Like [`write_atomic`], but the content is produced by `fill` writing into the temp file (for large outputs
/// that should not be buffered in memory first, e.g. a parquet writer).
pub fn write_atomic_with(path: impl AsRef<Path>, fill: impl FnOnce(&mut File) -> io::Result<()>) -> io::Result<()> {
    let path = path.as_ref();
    let tmp = tmp_sibling(path, "tmp")?;
    let result = (|| {
        let mut f = File::create(&tmp).map_err(|e| with_path(e, "cannot create", &tmp))?;
        fill(&mut f).map_err(|e| with_path(e, "cannot write", &tmp))?;
        f.sync_all().map_err(|e| with_path(e, "cannot fsync", &tmp))?;
        drop(f);
        fs::rename(&tmp, path).map_err(|e| with_path(e, "cannot rename into", path))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
        return result;
    }
    sync_dir(parent_of(path));
    Ok(())
}

/// A directory being written under a temporary name (`DIR.tmp-<pid>-<n>`) that appears under its final name only
/// on [`AtomicDir::commit`]. Dropping it uncommitted removes the temporary directory, so an error path leaves
/// nothing behind; a killed process leaves only a `*.tmp-*` directory that no reader will open as `DIR`.
#[derive(Debug)]
pub struct AtomicDir {
    tmp: PathBuf,
    target: PathBuf,
    committed: bool,
}

/// What [`AtomicDir::commit`] does when the final directory already exists.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Existing {
    /// Fail with `AlreadyExists` (the default for datasets: never clobber someone's data silently).
    Fail,
    /// Replace it: the old directory is renamed aside, the new one renamed in, then the old one deleted. Between
    /// the two renames the final path is briefly absent — never half-old, half-new.
    Replace,
}

impl AtomicDir {
    /// Start writing the directory that will become `target`. The parent of `target` is created if missing.
    pub fn begin(target: impl AsRef<Path>) -> io::Result<Self> {
        let target = target.as_ref().to_path_buf();
        let parent = parent_of(&target).to_path_buf();
        fs::create_dir_all(&parent).map_err(|e| with_path(e, "cannot create", &parent))?;
        let tmp = tmp_sibling(&target, "tmp")?;
        if tmp.exists() {
            // A leftover from a killed process that had our pid: it can never be committed, so it is garbage.
            fs::remove_dir_all(&tmp).map_err(|e| with_path(e, "cannot remove stale", &tmp))?;
        }
        fs::create_dir(&tmp).map_err(|e| with_path(e, "cannot create", &tmp))?;
        Ok(Self { tmp, target, committed: false })
    }

    /// The temporary directory to write into.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// The final directory name.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// fsync every file and directory written, then rename the temporary directory to the target.
    pub fn commit(mut self, existing: Existing) -> io::Result<PathBuf> {
        sync_tree(&self.tmp)?;
        let target_exists = self.target.symlink_metadata().is_ok();
        if target_exists {
            match existing {
                Existing::Fail => {
                    return Err(io::Error::new(
                        io::ErrorKind::AlreadyExists,
                        format!("{} already exists (refusing to overwrite)", self.target.display()),
                    ));
                }
                Existing::Replace => {
                    let old = tmp_sibling(&self.target, "old")?;
                    fs::rename(&self.target, &old).map_err(|e| with_path(e, "cannot move aside", &self.target))?;
                    if let Err(e) = fs::rename(&self.tmp, &self.target) {
                        // Put the old one back so a failed replace changes nothing.
                        let _ = fs::rename(&old, &self.target);
                        return Err(with_path(e, "cannot rename into", &self.target));
                    }
                    self.committed = true;
                    sync_dir(parent_of(&self.target));
                    let _ = if old.is_dir() { fs::remove_dir_all(&old) } else { fs::remove_file(&old) };
                    return Ok(self.target.clone());
                }
            }
        }
        fs::rename(&self.tmp, &self.target).map_err(|e| with_path(e, "cannot rename into", &self.target))?;
        self.committed = true;
        sync_dir(parent_of(&self.target));
        Ok(self.target.clone())
    }
}

impl Drop for AtomicDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_dir_all(&self.tmp);
        }
    }
}

fn sync_tree(dir: &Path) -> io::Result<()> {
    for entry in fs::read_dir(dir).map_err(|e| with_path(e, "cannot read", dir))? {
        let entry = entry?;
        let p = entry.path();
        if entry.file_type()?.is_dir() {
            sync_tree(&p)?;
        } else {
            File::open(&p).and_then(|f| f.sync_all()).map_err(|e| with_path(e, "cannot fsync", &p))?;
        }
    }
    sync_dir(dir);
    Ok(())
}

/// Build a directory atomically: `fill` writes into a temporary directory; on `Ok` it is committed as `target`,
/// on `Err` it is removed and `target` is untouched.
pub fn write_dir_atomic<E: From<io::Error>>(
    target: impl AsRef<Path>,
    existing: Existing,
    fill: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<PathBuf, E> {
    let dir = AtomicDir::begin(target)?;
    fill(dir.path())?;
    Ok(dir.commit(existing)?)
}

/// A file being written under a temporary name in its final directory (`.NAME.tmp-<pid>-<n>`, hidden, so no
/// reader that lists `*.jsonl` picks it up) that replaces `NAME` only on [`AtomicFile::commit`]. Dropping it
/// uncommitted removes the temporary file: an evaluation that fails leaves the previous trace untouched.
#[derive(Debug)]
pub struct AtomicFile {
    tmp: PathBuf,
    target: PathBuf,
    file: File,
    committed: bool,
}

impl AtomicFile {
    /// Start writing the file that will become `target`; temporaries a killed process of ours left for the same
    /// target (same name, a pid that no longer runs) are removed first.
    pub fn create(target: impl AsRef<Path>) -> io::Result<Self> {
        let target = target.as_ref().to_path_buf();
        let name = target.file_name().ok_or_else(|| {
            io::Error::new(io::ErrorKind::InvalidInput, format!("{} has no file name", target.display()))
        })?;
        remove_dead_temps(parent_of(&target), &format!(".{}.tmp-", name.to_string_lossy()))?;
        let mut hidden = std::ffi::OsString::from(".");
        hidden.push(name);
        let tmp = tmp_sibling(&target.with_file_name(hidden), "tmp")?;
        let file = File::create(&tmp).map_err(|e| with_path(e, "cannot create", &tmp))?;
        Ok(Self { tmp, target, file, committed: false })
    }

    /// The open temporary file.
    pub fn file(&mut self) -> &mut File {
        &mut self.file
    }

    /// The final name.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// fsync and rename over the target (replacing it), then fsync the directory.
    pub fn commit(mut self) -> io::Result<PathBuf> {
        self.file.sync_all().map_err(|e| with_path(e, "cannot fsync", &self.tmp))?;
        fs::rename(&self.tmp, &self.target).map_err(|e| with_path(e, "cannot rename into", &self.target))?;
        self.committed = true;
        sync_dir(parent_of(&self.target));
        Ok(self.target.clone())
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_file(&self.tmp);
        }
    }
}

/// Whether process `pid` may still be running. Only Linux can tell (`/proc`); elsewhere every pid counts as alive,
/// so nothing is removed that a live writer might still commit.
fn pid_alive(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    if cfg!(target_os = "linux") { Path::new("/proc").join(pid.to_string()).exists() } else { true }
}

/// Remove files in `dir` named `PREFIX<pid>-<n>` whose pid no longer runs (temporaries of killed writers).
fn remove_dead_temps(dir: &Path, prefix: &str) -> io::Result<()> {
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(with_path(e, "cannot read", dir)),
    };
    for entry in entries {
        let entry = entry?;
        let name = entry.file_name();
        let Some(rest) = name.to_str().and_then(|n| n.strip_prefix(prefix)) else { continue };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else { continue };
        if !pid_alive(pid) && entry.file_type()?.is_file() {
            let p = entry.path();
            fs::remove_file(&p).map_err(|e| with_path(e, "cannot remove stale", &p))?;
        }
    }
    Ok(())
}

/// An exclusive advisory lock on `.NAME.lock` beside `DIR/NAME` (hidden; created if missing, never deleted: removing a lock file another
/// process has open would let a third one lock a different inode). Read-modify-write updates of a shared file
/// (a run's `report.json`) hold it so concurrent writers never lose each other's entries. Released on drop.
#[derive(Debug)]
pub struct FileLock {
    _file: File,
}

impl FileLock {
    /// Block until the lock beside `path` is held.
    pub fn acquire(path: impl AsRef<Path>) -> io::Result<Self> {
        let path = path.as_ref();
        let mut name = std::ffi::OsString::from(".");
        name.push(path.file_name().unwrap_or_default());
        name.push(".lock");
        let lock = path.with_file_name(name);
        fs::create_dir_all(parent_of(&lock)).map_err(|e| with_path(e, "cannot create", parent_of(&lock)))?;
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock)
            .map_err(|e| with_path(e, "cannot open", &lock))?;
        file.lock().map_err(|e| with_path(e, "cannot lock", &lock))?;
        Ok(Self { _file: file })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_atomic_replaces_contents_and_leaves_no_temp() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = fs::read_dir(d.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn failed_fill_keeps_old_file_and_removes_temp() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.bin");
        write_atomic(&p, b"old").unwrap();
        let err = write_atomic_with(&p, |f| {
            f.write_all(b"partial")?;
            Err(io::Error::other("killed"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("killed"));
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn write_atomic_into_missing_dir_names_the_path() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("nope").join("a.bin");
        let err = write_atomic(&p, b"x").unwrap_err();
        assert!(err.to_string().contains("nope"), "{err}");
    }

    #[test]
    fn dir_appears_only_on_commit() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("ds");
        let dir = AtomicDir::begin(&target).unwrap();
        fs::write(dir.path().join("x"), b"1").unwrap();
        assert!(!target.exists());
        dir.commit(Existing::Fail).unwrap();
        assert_eq!(fs::read(target.join("x")).unwrap(), b"1");
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn dropped_dir_is_removed() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("ds");
        {
            let dir = AtomicDir::begin(&target).unwrap();
            fs::write(dir.path().join("x"), b"1").unwrap();
        }
        assert!(!target.exists());
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 0);
    }

    #[test]
    fn commit_refuses_or_replaces_existing() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("ds");
        write_dir_atomic::<io::Error>(&target, Existing::Fail, |p| fs::write(p.join("v"), b"1")).unwrap();
        let err =
            write_dir_atomic::<io::Error>(&target, Existing::Fail, |p| fs::write(p.join("v"), b"2")).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::AlreadyExists);
        assert_eq!(fs::read(target.join("v")).unwrap(), b"1");
        write_dir_atomic::<io::Error>(&target, Existing::Replace, |p| fs::write(p.join("v"), b"2")).unwrap();
        assert_eq!(fs::read(target.join("v")).unwrap(), b"2");
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 1, "old copy must be deleted");
    }

    #[test]
    fn failed_fill_leaves_target_untouched() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("ds");
        let r = write_dir_atomic::<io::Error>(&target, Existing::Replace, |p| {
            fs::write(p.join("v"), b"partial")?;
            Err(io::Error::other("boom"))
        });
        assert!(r.is_err());
        assert!(!target.exists());
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 0);
    }

    #[test]
    fn atomic_file_appears_only_on_commit_and_vanishes_on_drop() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("t.jsonl");
        fs::write(&p, b"old").unwrap();
        let mut f = AtomicFile::create(&p).unwrap();
        f.file().write_all(b"new").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"old", "the target is untouched until commit");
        drop(f);
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 1, "an abandoned write leaves no temporary");
        let mut f = AtomicFile::create(&p).unwrap();
        f.file().write_all(b"new").unwrap();
        f.commit().unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"new");
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn atomic_file_removes_temporaries_of_dead_writers_only() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("t.jsonl");
        // pid 0 is never a user process; our own pid is alive; another target's temporary is not ours to touch.
        let dead = d.path().join(".t.jsonl.tmp-0-0");
        let alive = d.path().join(format!(".t.jsonl.tmp-{}-99", std::process::id()));
        let other = d.path().join(".u.jsonl.tmp-0-0");
        for f in [&dead, &alive, &other] {
            fs::write(f, b"x").unwrap();
        }
        let f = AtomicFile::create(&p).unwrap();
        drop(f);
        assert_eq!((dead.exists(), alive.exists(), other.exists()), (cfg!(not(target_os = "linux")), true, true));
    }

    #[test]
    fn file_lock_serializes_read_modify_write() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("count");
        fs::write(&p, b"0").unwrap();
        std::thread::scope(|s| {
            for _ in 0..8 {
                s.spawn(|| {
                    for _ in 0..20 {
                        let _l = FileLock::acquire(&p).unwrap();
                        let n: u32 = fs::read_to_string(&p).unwrap().parse().unwrap();
                        write_atomic(&p, (n + 1).to_string().as_bytes()).unwrap();
                    }
                });
            }
        });
        assert_eq!(fs::read_to_string(&p).unwrap(), "160");
        assert!(d.path().join(".count.lock").exists());
    }
}
