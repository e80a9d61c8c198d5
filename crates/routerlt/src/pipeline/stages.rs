//! Cached, resumable stages. Each stage writes into `RUN/<name>/` and, when it completes, a marker
//! `RUN/<name>/.stage.json` holding its key: the SHA-256 of its typed, path-free configuration (serde JSON, keys
//! sorted), of [`PIPELINE_REVISION`], *and of the keys of every stage the runner went through before it*. Paths
//! are not part of any key, so a moved run directory, or one named by a relative instead of an absolute path, is
//! still cached. A re-run skips a stage whose marker matches; a killed or reconfigured stage is
//! redone from scratch (its folder is cleared first), and so is everything after it — a retrained generalist
//! invalidates the encoder, specialists, routing data and evaluations built on it. (Keyed by its own
//! configuration alone, an evaluation would stay cached after its specialists were retrained, and a re-run would
//! report the replaced specialists' numbers.)

use anyhow::Context;
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::time::Instant;

const MARKER: &str = ".stage.json";

/// Revision of the pipeline's stage semantics, part of every stage key: raise it when a stage's code changes
/// what it produces for the same configuration (the benchmark's own revision is part of the demonstrations' key).
pub const PIPELINE_REVISION: u32 = 2;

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
    /// For a cached stage: the wall seconds and peak RSS its marker recorded when it ran (`None` for a marker
    /// without them: the fields are optional in `.stage.json`).
    pub when_run: Option<(f64, Option<f64>)>,
}

impl StageTiming {
    /// Wall seconds and peak RSS of the stage's actual run: this invocation's, or the one its marker recorded.
    pub fn of_run(&self) -> Option<(f64, Option<f64>)> {
        if self.ran { Some((self.seconds, self.peak_rss_mib)) } else { self.when_run }
    }
}

/// Runs stages into a run directory.
pub struct StageRunner {
    run_dir: PathBuf,
    /// Timings in execution order.
    pub timings: Vec<StageTiming>,
    /// Key of the last stage gone through (run or cached); empty before the first.
    lineage: String,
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
        Ok(Self { run_dir: run_dir.to_path_buf(), timings: Vec::new(), lineage: String::new() })
    }

    /// The run directory.
    pub fn dir(&self) -> &Path {
        &self.run_dir
    }

    /// The key a stage with `config` gets at this point of the run: its configuration after everything upstream.
    fn stage_key<T: Serialize>(&self, config: &T) -> anyhow::Result<String> {
        // A `fast-kernels` build computes other floats (Cargo.toml), so its stages are not the default build's:
        // it keys them apart, and a run folder never mixes the two. The default build's keys stay as they were.
        // The tag names the fast build's kernels: "+fused" since the models run on `kernels`' fused ops, whose
        // floats differ from the earlier fast build's, so that build's stages are not reused either.
        if cfg!(feature = "fast-kernels") {
            config_hash(&(config, &self.lineage, PIPELINE_REVISION, "fast-kernels+fused"))
        } else {
            config_hash(&(config, &self.lineage, PIPELINE_REVISION))
        }
    }

    /// Whether stage `name` completed with this configuration after the same upstream stages (tests ask this;
    /// [`Self::run`] checks the key it has already computed).
    #[cfg(test)]
    pub fn is_complete<T: Serialize>(&self, name: &str, config: &T) -> anyhow::Result<bool> {
        Ok(self.matching_marker(name, &self.stage_key(config)?).is_some())
    }

    /// `RUN/<name>/.stage.json`, if it records `key`.
    fn matching_marker(&self, name: &str, key: &str) -> Option<serde_json::Value> {
        self.marker(name).filter(|v| v.get("stage_key").and_then(|h| h.as_str()) == Some(key))
    }

    /// `RUN/<name>/.stage.json`, parsed, if present and valid JSON.
    fn marker(&self, name: &str) -> Option<serde_json::Value> {
        let text = std::fs::read_to_string(self.run_dir.join(name).join(MARKER)).ok()?;
        serde_json::from_str(&text).ok()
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
        let key = self.stage_key(config)?;
        let mut when_run = None;
        let ran = if let Some(v) = self.matching_marker(name, &key) {
            when_run = v
                .get("wall_s")
                .and_then(serde_json::Value::as_f64)
                .map(|s| (s, v.get("peak_rss_mib").and_then(serde_json::Value::as_f64)));
            false
        } else {
            if dir.exists() {
                std::fs::remove_dir_all(&dir).with_context(|| format!("clearing stale stage {}", dir.display()))?;
            }
            std::fs::create_dir_all(&dir)?;
            f(&dir).with_context(|| format!("stage {name}"))?;
            let marker = serde_json::json!({
                "stage": name,
                "stage_key": key,
                "upstream_key": self.lineage,
                "config_hash": config_hash(config)?,
                "config": config,
                "wall_s": start.elapsed().as_secs_f64(),
                "peak_rss_mib": peak_rss_mib(),
            });
            routerlt_data::atomic::write_atomic(
                dir.join(MARKER),
                serde_json::to_string_pretty(&marker)?.as_bytes(),
            )
            .with_context(|| format!("writing {}", dir.join(MARKER).display()))?;
            true
        };
        self.lineage = key;
        self.timings.push(StageTiming {
            name: name.to_string(),
            ran,
            seconds: start.elapsed().as_secs_f64(),
            peak_rss_mib: peak_rss_mib(),
            when_run,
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
        // Every re-run is a fresh runner over the same folder, as a re-invoked `reproduce` is.
        let runner = || StageRunner::new(dir.path()).unwrap();
        let mut calls = 0;
        assert!(
            runner()
                .run("a", &1u32, |d| {
                    calls += 1;
                    std::fs::write(d.join("x"), "1").map_err(Into::into)
                })
                .unwrap()
        );
        assert!(
            !runner()
                .run("a", &1u32, |_| {
                    calls += 1;
                    Ok(())
                })
                .unwrap()
        );
        assert!(
            runner()
                .run("a", &2u32, |d| {
                    calls += 1;
                    assert!(!d.join("x").exists());
                    Ok(())
                })
                .unwrap()
        );
        assert_eq!(calls, 2);
        // A cached stage reports the wall time its marker recorded when it ran.
        let mut r = runner();
        r.run("a", &2u32, |_| Ok(())).unwrap();
        let t = &r.timings[0];
        assert!(!t.ran);
        let (secs, rss) = t.of_run().expect("the marker records the run's wall time");
        assert!((0.0..60.0).contains(&secs), "{secs}");
        assert_eq!(rss.is_some(), cfg!(target_os = "linux"));
        // A stage that fails leaves no marker and is redone.
        let mut r = runner();
        assert!(r.run("b", &0u32, |_| anyhow::bail!("killed")).is_err());
        assert!(!runner().is_complete("b", &0u32).unwrap());
    }

    /// A retrained upstream stage redoes every stage after it, even one whose own configuration is unchanged (the
    /// eval here): keyed by its own configuration only, an evaluation of retrained specialists would stay cached
    /// and report the replaced ones.
    #[test]
    fn regression_a_redone_stage_invalidates_every_later_stage() {
        let dir = tempfile::tempdir().unwrap();
        let pass = |up: u32, calls: &mut Vec<&'static str>| {
            let mut r = StageRunner::new(dir.path()).unwrap();
            r.run("train", &up, |_| {
                calls.push("train");
                Ok(())
            })
            .unwrap();
            r.run("eval", &7u32, |_| {
                calls.push("eval");
                Ok(())
            })
            .unwrap();
        };
        let mut calls = Vec::new();
        pass(1, &mut calls);
        pass(1, &mut calls);
        assert_eq!(calls, ["train", "eval"], "an unchanged run is all cached");
        pass(2, &mut calls);
        assert_eq!(calls, ["train", "eval", "train", "eval"], "the eval of a retrained model is redone");
        pass(2, &mut calls);
        assert_eq!(calls.len(), 4);
    }
}
