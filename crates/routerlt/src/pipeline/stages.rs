//! Cached, resumable stages. Each stage writes into `RUN/<name>/` and, when it completes, a marker
//! `RUN/<name>/.stage.json` holding the SHA-256 of its configuration. A re-run skips a stage whose marker matches
//! its configuration; a killed or reconfigured stage is redone from scratch (its folder is cleared first).

use anyhow::Context;
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::time::Instant;

const MARKER: &str = ".stage.json";

/// Wall time and memory of one stage.
#[derive(Clone, Debug, Serialize)]
pub struct StageTiming {
    /// Stage name.
    pub name: String,
    /// Whether it ran (false: cached).
    pub ran: bool,
    /// Wall seconds.
    pub seconds: f64,
    /// Peak resident set of the process so far (MiB), from /proc/self/status `VmHWM`.
    pub peak_rss_mib: Option<f64>,
}

/// Runs stages into a run directory.
pub struct StageRunner {
    run_dir: PathBuf,
    /// Timings in execution order.
    pub timings: Vec<StageTiming>,
}

/// SHA-256 of a configuration's JSON.
pub fn config_hash<T: Serialize>(config: &T) -> anyhow::Result<String> {
    let json = serde_json::to_vec(config)?;
    Ok(Sha256::digest(&json).iter().map(|b| format!("{b:02x}")).collect())
}

/// Peak RSS of this process in MiB (Linux).
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

impl StageRunner {
    /// A runner over `run_dir` (created if missing).
    pub fn new(run_dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
        Ok(Self { run_dir: run_dir.to_path_buf(), timings: Vec::new() })
    }

    /// The run directory.
    pub fn dir(&self) -> &Path {
        &self.run_dir
    }

    /// Whether stage `name` completed with this configuration.
    pub fn is_complete<T: Serialize>(&self, name: &str, config: &T) -> anyhow::Result<bool> {
        let marker = self.run_dir.join(name).join(MARKER);
        let Ok(text) = std::fs::read_to_string(&marker) else { return Ok(false) };
        let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        Ok(v.get("config_hash").and_then(|h| h.as_str()) == Some(config_hash(config)?.as_str()))
    }

    /// Run stage `name` unless it already completed with `config`. `f` gets the stage folder (fresh when it runs).
    pub fn run<T: Serialize>(
        &mut self,
        name: &str,
        config: &T,
        f: impl FnOnce(&Path) -> anyhow::Result<()>,
    ) -> anyhow::Result<bool> {
        let dir = self.run_dir.join(name);
        let start = Instant::now();
        let ran = if self.is_complete(name, config)? {
            false
        } else {
            if dir.exists() {
                std::fs::remove_dir_all(&dir).with_context(|| format!("clearing stale stage {}", dir.display()))?;
            }
            std::fs::create_dir_all(&dir)?;
            f(&dir).with_context(|| format!("stage {name}"))?;
            let marker =
                serde_json::json!({ "stage": name, "config_hash": config_hash(config)?, "config": config });
            routerlt_data::atomic::write_atomic(
                dir.join(MARKER),
                serde_json::to_string_pretty(&marker)?.as_bytes(),
            )
            .with_context(|| format!("writing {}", dir.join(MARKER).display()))?;
            true
        };
        self.timings.push(StageTiming {
            name: name.to_string(),
            ran,
            seconds: start.elapsed().as_secs_f64(),
            peak_rss_mib: peak_rss_mib(),
        });
        Ok(ran)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_are_cached_by_config_hash() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = StageRunner::new(dir.path()).unwrap();
        let mut calls = 0;
        assert!(
            r.run("a", &1u32, |d| {
                calls += 1;
                std::fs::write(d.join("x"), "1").map_err(Into::into)
            })
            .unwrap()
        );
        assert!(
            !r.run("a", &1u32, |_| {
                calls += 1;
                Ok(())
            })
            .unwrap()
        );
        assert!(
            r.run("a", &2u32, |d| {
                calls += 1;
                assert!(!d.join("x").exists());
                Ok(())
            })
            .unwrap()
        );
        assert_eq!(calls, 2);
        // A stage that fails leaves no marker and is redone.
        assert!(r.run("b", &0u32, |_| anyhow::bail!("killed")).is_err());
        assert!(!r.is_complete("b", &0u32).unwrap());
    }
}
