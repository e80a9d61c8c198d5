//! From routing-dataset rows (one per control step: episode, t, z_t, ȳ_t, y_t, split, source) to the decision
//! windows the selector is fitted on and the per-episode layout the stabilizer grid search replays.
//!
//! Format `routerlt-routing-jsonl/2` adds, beside `/1`'s fields, each row's `source` (`"privileged"`: collected
//! under privileged routing; `"relabel-R"`: a rollout of the deployed RouteRLT in relabel round R, labelled with
//! the privileged phase of the state it reached) and, in `meta.json`, the collection's task variants and camera
//! size, the relabel rounds' rollouts and each round's fit. A `/1` dataset reads as privileged rows only.
//!
//! Only decision steps (t mod Δ_r = 0) become windows — the selector is queried there and nowhere else, and z_t
//! is freshly encoded there — while every step's label is kept for J_val and the routing metrics.

use super::{RouterError, WindowSpec, WindowedSplit, router_bail};
use routerlt_core::ControllerId;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::Path;

/// Which split an episode belongs to (split by episode, never by step).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// 𝒟_tr.
    Train,
    /// 𝒟_val.
    Val,
}

/// One control step of a routing dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RoutingRow {
    /// Episode index.
    pub episode: u64,
    /// Control step t.
    pub t: u64,
    /// z_t, d_z values where the runtime encoded o_t (always at decisions); empty elsewhere.
    #[serde(default)]
    pub z: Vec<f32>,
    /// ȳ_t = g(y_t): controller index (0 = VLA).
    pub label: u8,
    /// y_t: index of the privileged phase, where the env defines phases.
    pub privileged_phase: Option<u32>,
    /// The episode's split.
    pub split: Split,
    /// Where the row came from (absent in format `/1`: privileged routing).
    #[serde(default)]
    pub source: RowSource,
}

/// Where a routing row came from: the analysis can weight or drop either kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum RowSource {
    /// A rollout under privileged routing (`collect routing`), written `"privileged"`.
    #[default]
    Privileged,
    /// A rollout of the deployed RouteRLT (learned router + stabilizer + specialists) in relabel round R ≥ 1,
    /// written `"relabel-R"`; its labels are the privileged phase of the states that rollout reached.
    Relabel(u32),
}

impl RowSource {
    /// 0 for privileged rows, R for relabel round R.
    pub fn round(self) -> u32 {
        match self {
            Self::Privileged => 0,
            Self::Relabel(r) => r,
        }
    }
}

impl From<RowSource> for String {
    fn from(s: RowSource) -> String {
        match s {
            RowSource::Privileged => "privileged".into(),
            RowSource::Relabel(r) => format!("relabel-{r}"),
        }
    }
}

impl TryFrom<String> for RowSource {
    type Error = crate::Error;

    fn try_from(s: String) -> Result<Self, crate::Error> {
        if s == "privileged" {
            return Ok(Self::Privileged);
        }
        match s.strip_prefix("relabel-").map(str::parse::<u32>) {
            Some(Ok(r)) if r >= 1 => Ok(Self::Relabel(r)),
            _ => Err(crate::Error::config(
                "source",
                format!("source {s:?}: expected \"privileged\" or \"relabel-R\" with a round R ≥ 1"),
            )),
        }
    }
}

/// A validation episode's place in [`RoutingSplits::val`].
#[derive(Clone, Debug, PartialEq)]
pub struct ValLayout {
    /// Episode index.
    pub episode: u64,
    /// ȳ_t at every step.
    pub labels: Vec<ControllerId>,
    /// Decision steps of the episode.
    pub decision_steps: Vec<usize>,
    /// Index of the episode's first window in the validation split.
    pub first_window: usize,
}

/// Training and validation windows plus what standardization and the grid search need.
#[derive(Clone, Debug, PartialEq)]
pub struct RoutingSplits {
    /// Training decision windows.
    pub train: WindowedSplit,
    /// Training single latents at decision steps (`n · d_z`), for [`super::Standardization::fit`].
    pub train_latents: Vec<f32>,
    /// Validation decision windows, episode after episode.
    pub val: WindowedSplit,
    /// Validation episodes in the order of `val`.
    pub val_episodes: Vec<ValLayout>,
    /// Episodes per split (train, val).
    pub episodes: (usize, usize),
}

/// Group `rows` by episode, check each episode (one split, steps 0..T with no gap, every z of length d_z and
/// finite, labels inside the bank of `controllers`) and build the windows.
pub fn build_splits(
    rows: &[RoutingRow],
    spec: WindowSpec,
    d_z: usize,
    controllers: usize,
) -> Result<RoutingSplits, RouterError> {
    spec.validate()?;
    let mut by_ep: BTreeMap<u64, Vec<&RoutingRow>> = BTreeMap::new();
    for r in rows {
        by_ep.entry(r.episode).or_default().push(r);
    }
    let empty = |w| WindowedSplit { d_z, w, windows: Vec::new(), labels: Vec::new() };
    let mut out = RoutingSplits {
        train: empty(spec.w),
        train_latents: Vec::new(),
        val: empty(spec.w),
        val_episodes: Vec::new(),
        episodes: (0, 0),
    };
    let mut latents = Vec::new();
    for (ep, mut steps) in by_ep {
        steps.sort_by_key(|r| r.t);
        let split = steps[0].split;
        latents.clear();
        let mut labels = Vec::with_capacity(steps.len());
        let mut decision_labels = Vec::new();
        let mut decision_steps = Vec::new();
        for (i, r) in steps.iter().enumerate() {
            if r.t != i as u64 {
                router_bail!(
                    "routing episode {ep}: step {} follows step {} (steps must run 0, 1, 2, … without gaps or repeats)",
                    r.t,
                    i as i64 - 1
                );
            }
            if r.split != split {
                router_bail!(
                    "routing episode {ep}: step {} is in split {:?} but the episode started in {split:?}",
                    r.t,
                    r.split
                );
            }
            // z is only required where the runtime encoded o_t: at decisions (other rows may leave it empty).
            let decision = spec.is_decision(r.t);
            if decision && r.z.is_empty() {
                router_bail!(
                    "routing episode {ep} step {}: no z_t recorded at this router decision (Δ_r = {}); the dataset's \
                     latents are only fresh at its own collection decisions, so Δ_r must be a multiple of the \
                     collection Δ_r",
                    r.t,
                    spec.delta_r
                );
            }
            if (decision || !r.z.is_empty()) && r.z.len() != d_z {
                router_bail!("routing episode {ep} step {}: z has {} values, expected d_z = {d_z}", r.t, r.z.len());
            }
            if r.z.iter().any(|v| !v.is_finite()) {
                router_bail!("routing episode {ep} step {}: z holds a non-finite value", r.t);
            }
            if r.label as usize >= controllers {
                router_bail!(
                    "routing episode {ep} step {}: label {} is outside the bank of {controllers} controllers",
                    r.t,
                    r.label
                );
            }
            labels.push(ControllerId(r.label));
            if decision {
                latents.extend_from_slice(&r.z);
                decision_labels.push(r.label);
                decision_steps.push(r.t as usize);
            }
        }
        let target = match split {
            Split::Train => {
                out.episodes.0 += 1;
                out.train_latents.extend_from_slice(&latents);
                &mut out.train
            }
            Split::Val => {
                out.episodes.1 += 1;
                out.val_episodes.push(ValLayout {
                    episode: ep,
                    labels,
                    decision_steps,
                    first_window: out.val.len(),
                });
                &mut out.val
            }
        };
        spec.episode_windows(&latents, d_z, &mut target.windows)?;
        target.labels.extend_from_slice(&decision_labels);
    }
    if out.episodes.0 == 0 || out.episodes.1 == 0 {
        router_bail!(
            "routing dataset needs training and validation episodes, found {} and {}",
            out.episodes.0,
            out.episodes.1
        );
    }
    Ok(out)
}

/// `meta.json` of a routing dataset directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoutingMeta {
    /// Format tag, [`ROUTING_FORMAT`].
    pub format: String,
    /// Env the rollouts ran in.
    pub env: String,
    /// 𝒦, the privileged phase names.
    pub phase_names: Vec<String>,
    /// Critical phases in specialist order (defines g).
    pub critical_phases: Vec<String>,
    /// Control rate in Hz (to turn Δ in seconds into steps).
    pub control_hz: f32,
    /// Δ_r the rollouts were routed with: z_t is freshly encoded at every multiple of it.
    pub delta_r: usize,
    /// d_z.
    pub d_z: usize,
    /// |𝒞|.
    pub controllers: usize,
    /// Episodes per split.
    pub train_episodes: usize,
    /// Episodes per split.
    pub val_episodes: usize,
    /// Seed of the collection: privileged episode i was reset with seed `seed + i`.
    pub seed: u64,
    /// Task variants the privileged episodes took in turn (empty: the env's choice; absent in format `/1`).
    #[serde(default)]
    pub tasks: Vec<String>,
    /// Camera size of the rollouts (absent in format `/1`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_size: Option<u32>,
    /// The relabel rounds' rollouts, round 1 first (empty: privileged rows only).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub relabel: Vec<super::relabel::RelabelRollouts>,
    /// The fit of each round on the rows up to it: round 0 on the privileged rows, round R on the union with
    /// relabel rounds 1…R (empty: never refitted by `train router --relabel-rounds`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rounds: Vec<super::relabel::RoundMetrics>,
}

/// Format tag of the routing dataset written by [`write_routing_dataset`].
pub const ROUTING_FORMAT: &str = "routerlt-routing-jsonl/2";

/// Format tags [`read_routing_dataset`] reads: `/1` has no row sources and no relabel rounds (every row is
/// privileged).
pub const ROUTING_FORMATS_READ: [&str; 2] = ["routerlt-routing-jsonl/1", ROUTING_FORMAT];

/// Write a routing dataset directory atomically: `meta.json` and `steps.jsonl` (one [`RoutingRow`] per line).
pub fn write_routing_dataset(dir: &Path, meta: &RoutingMeta, rows: &[RoutingRow]) -> Result<(), RouterError> {
    let io = |e: std::io::Error| RouterError::Invalid(format!("writing routing dataset {}: {e}", dir.display()));
    routerlt_data::write_dir_atomic(
        dir,
        routerlt_data::Existing::Replace,
        |tmp: &Path| -> Result<(), RouterError> {
            let meta_bytes = serde_json::to_vec_pretty(meta).map_err(|e| RouterError::Invalid(e.to_string()))?;
            std::fs::write(tmp.join("meta.json"), meta_bytes).map_err(io)?;
            let f = std::fs::File::create(tmp.join("steps.jsonl")).map_err(io)?;
            let mut w = std::io::BufWriter::new(f);
            for r in rows {
                serde_json::to_writer(&mut w, r).map_err(|e| RouterError::Invalid(e.to_string()))?;
                w.write_all(b"\n").map_err(io)?;
            }
            w.flush().map_err(io)?;
            Ok(())
        },
    )
    .map_err(|e| RouterError::Invalid(format!("{}: {e}", dir.display())))?;
    Ok(())
}

/// Read a routing dataset directory; errors name the file and line.
pub fn read_routing_dataset(dir: &Path) -> Result<(RoutingMeta, Vec<RoutingRow>), RouterError> {
    let meta_path = dir.join("meta.json");
    let bytes =
        std::fs::read(&meta_path).map_err(|e| RouterError::Invalid(format!("{}: {e}", meta_path.display())))?;
    let meta: RoutingMeta = serde_json::from_slice(&bytes)
        .map_err(|e| RouterError::Invalid(format!("{}: {e}", meta_path.display())))?;
    if !ROUTING_FORMATS_READ.contains(&meta.format.as_str()) {
        router_bail!("{}: format {:?} is not one of {ROUTING_FORMATS_READ:?}", meta_path.display(), meta.format);
    }
    let steps = dir.join("steps.jsonl");
    let f = std::fs::File::open(&steps).map_err(|e| RouterError::Invalid(format!("{}: {e}", steps.display())))?;
    let mut rows = Vec::new();
    for (i, line) in BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|e| RouterError::Invalid(format!("{} line {}: {e}", steps.display(), i + 1)))?;
        if line.trim().is_empty() {
            continue;
        }
        let row: RoutingRow = serde_json::from_str(&line)
            .map_err(|e| RouterError::Invalid(format!("{} line {}: {e}", steps.display(), i + 1)))?;
        rows.push(row);
    }
    Ok((meta, rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(ep: u64, t: u64, split: Split) -> RoutingRow {
        RoutingRow {
            episode: ep,
            t,
            z: vec![t as f32],
            label: u8::from(t >= 4),
            privileged_phase: None,
            split,
            source: RowSource::Privileged,
        }
    }

    #[test]
    fn decisions_become_windows_and_all_steps_keep_labels() {
        let spec = WindowSpec { w: 2, stride: 2, delta_r: 2 };
        let mut rows: Vec<_> = (0..6).map(|t| row(0, t, Split::Train)).collect();
        rows.extend((0..5).rev().map(|t| row(1, t, Split::Val)));
        let s = build_splits(&rows, spec, 1, 2).unwrap();
        assert_eq!(s.train.windows, vec![0., 0., 0., 2., 2., 4.]);
        assert_eq!(s.train.labels, vec![0, 0, 1]);
        assert_eq!(s.train_latents, vec![0., 2., 4.]);
        assert_eq!(s.val.len(), 3);
        assert_eq!(s.val_episodes[0].labels.len(), 5);
        assert_eq!(s.val_episodes[0].decision_steps, vec![0, 2, 4]);
    }

    #[test]
    fn gap_in_steps_is_reported_with_episode() {
        let rows = vec![row(3, 0, Split::Train), row(3, 2, Split::Train), row(4, 0, Split::Val)];
        let err = build_splits(&rows, WindowSpec { w: 2, stride: 2, delta_r: 2 }, 1, 2).unwrap_err();
        assert!(err.to_string().contains("episode 3"), "{err}");
    }

    #[test]
    fn dataset_round_trips_and_bad_line_is_named() {
        let d = tempfile::tempdir().unwrap();
        let meta = RoutingMeta {
            format: ROUTING_FORMAT.into(),
            env: "test".into(),
            phase_names: vec!["a".into(), "b".into()],
            critical_phases: vec!["b".into()],
            control_hz: 20.0,
            delta_r: 2,
            d_z: 1,
            controllers: 2,
            train_episodes: 1,
            val_episodes: 0,
            seed: 0,
            tasks: Vec::new(),
            image_size: None,
            relabel: Vec::new(),
            rounds: Vec::new(),
        };
        let rows: Vec<_> = (0..3).map(|t| row(0, t, Split::Train)).collect();
        let dir = d.path().join("routing");
        write_routing_dataset(&dir, &meta, &rows).unwrap();
        let (m2, r2) = read_routing_dataset(&dir).unwrap();
        assert_eq!((m2, r2), (meta, rows));
        std::fs::write(dir.join("steps.jsonl"), "{\"episode\": 0}\n").unwrap();
        let err = read_routing_dataset(&dir).unwrap_err().to_string();
        assert!(err.contains("steps.jsonl line 1"), "{err}");
    }

    #[test]
    fn a_format_1_dataset_reads_as_privileged_rows_and_a_bad_source_is_named() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("routing");
        std::fs::create_dir_all(&dir).unwrap();
        let meta = r#"{"format": "routerlt-routing-jsonl/1", "env": "pick-place", "phase_names": ["a", "b"],
            "critical_phases": ["b"], "control_hz": 20.0, "delta_r": 1, "d_z": 1, "controllers": 2,
            "train_episodes": 1, "val_episodes": 1, "seed": 7}"#;
        std::fs::write(dir.join("meta.json"), meta).unwrap();
        let line = r#"{"episode": 0, "t": 0, "z": [0.5], "label": 0, "privileged_phase": 0, "split": "train"}"#;
        std::fs::write(dir.join("steps.jsonl"), format!("{line}\n")).unwrap();
        let (m, rows) = read_routing_dataset(&dir).unwrap();
        assert!(m.relabel.is_empty() && m.rounds.is_empty() && m.tasks.is_empty());
        assert_eq!(rows[0].source, RowSource::Privileged);
        let bad = line.replace(r#""split": "train""#, r#""split": "train", "source": "relabel-0""#);
        std::fs::write(dir.join("steps.jsonl"), format!("{bad}\n")).unwrap();
        let err = read_routing_dataset(&dir).unwrap_err().to_string();
        assert!(err.contains("steps.jsonl line 1") && err.contains("relabel-0") && err.contains("R ≥ 1"), "{err}");
        std::fs::write(dir.join("meta.json"), meta.replace("jsonl/1", "jsonl/9")).unwrap();
        let err = read_routing_dataset(&dir).unwrap_err().to_string();
        assert!(err.contains("meta.json") && err.contains("jsonl/9"), "{err}");
    }

    #[test]
    fn row_sources_round_trip_as_strings() {
        for s in [RowSource::Privileged, RowSource::Relabel(1), RowSource::Relabel(12)] {
            let j = serde_json::to_string(&s).unwrap();
            assert_eq!(serde_json::from_str::<RowSource>(&j).unwrap(), s, "{j}");
        }
        assert_eq!(serde_json::to_string(&RowSource::Relabel(2)).unwrap(), "\"relabel-2\"");
        assert!(serde_json::from_str::<RowSource>("\"relabel-x\"").is_err());
    }

    #[test]
    fn missing_validation_split_is_an_error() {
        let rows = vec![row(0, 0, Split::Train)];
        assert!(build_splits(&rows, WindowSpec { w: 2, stride: 2, delta_r: 2 }, 1, 2).is_err());
    }
}
