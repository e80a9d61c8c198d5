//! Stage 0: scripted expert demonstrations into a LeRobotDataset v3.0 directory (`routerlt demos`, and
//! `reproduce`'s `demos` stage).
//!
//! Every episode is recorded by default, successful or not, with its outcome in the episodes table's `success`
//! column: failures are data too (for the router's labels, for analysing the expert) and dropping them is a
//! loader-side decision. `--successes-only` keeps only successful episodes, which is what behaviour cloning
//! usually trains on. The recorded action is the expert's action clamped to the env's bounds — exactly what the
//! env executed. The `controller` column is 0: the scripted expert stands in for the generalist's
//! demonstrator, not for any RL specialist.
//!
//! Episode `e` is reset with a seed drawn from `ChaCha8Rng(seed)`, so the same `--seed` reproduces the
//! dataset bit for bit, and datasets with different seeds do not share episodes.
//!
//! From a remote scene (`--env libero:ADDR`, real LIBERO through the bridge) it records with the server's
//! privileged scripted expert (`EnvService.Expert`); `--max-steps` caps an episode (the last frame is then
//! marked done), which keeps a CI check of a slow renderer short. Several endpoints of one env
//! (`--env libero:H1:P1,H2:P2` or `libero:@FILE`) record in parallel, one worker each, into the dataset one
//! endpoint would write ([`collect_from_sources`]).
//!
//! `--out` is checked before any episode runs ([`check_out`]): it may be absent, an empty folder, or (with
//! `--force`) a dataset to replace (a folder with `meta/info.json`); a run directory, a checkpoint, any other
//! folder or a plain file is refused (exit code 2) and left untouched, `--force` or not.

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_core::{
    ControllerId, Env, EnvError, EnvSpec, Observation, ResetOptions, SpreadError, SpreadStats,
    spread_over_endpoints,
};
use routerlt_data::lerobot::{DatasetConfig, DatasetSummary, DatasetWriter, FrameRecord};
use routerlt_data::{Existing, Expected, Shape};
use routerlt_sim::{SimConfig, SimEnv};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// `routerlt demos`'s typed configuration (stage 0 of `reproduce`). Its serde form, with the paths and the
/// switches that do not change the dataset skipped, is the stage's cache key.
#[derive(Debug, Serialize)]
pub struct DemosStage {
    /// Env: pick-place or cable-insertion.
    pub task: routerlt_sim::Task,
    /// Number of episodes to run (with --successes-only, fewer may be kept).
    pub episodes: u32,
    /// σ of the expert's Gaussian action noise (normalized action units).
    pub noise: f32,
    /// Seed of the episode seeds.
    pub seed: u64,
    /// Output dataset directory: new, empty, or (with --force) a dataset to replace.
    #[serde(skip)]
    pub out: PathBuf,
    /// Camera width and height in pixels.
    pub image_size: u32,
    /// Keep only episodes that reached task success.
    pub successes_only: bool,
    /// Replace an existing dataset at --out (a folder with meta/info.json; nothing else is ever replaced).
    #[serde(skip)]
    pub force: bool,
    /// Reset option `task`, the items taken in turn episode by episode (pick-place: target items, e.g.
    /// `--item "tomato sauce,butter,chocolate pudding"`); default: the env's choice per seed.
    pub item: Vec<String>,
    /// Reset option `protocol` (cable-insertion: operator-aligned | autonomous).
    pub protocol: Option<String>,
    /// Hide the progress bar.
    #[serde(skip)]
    pub quiet: bool,
    /// DART demonstrations: execute the noisy expert action but record the expert's noise-free action as
    /// `action`, so the dataset shows corrections from perturbed states rather than the noise itself.
    pub dart: bool,
}

/// What a collection run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Collected {
    /// Episodes run.
    pub run: u32,
    /// Of those, successful.
    pub successes: u32,
    /// The written dataset.
    pub dataset: DatasetSummary,
    /// Episodes restarted from their reset on another env endpoint because theirs failed mid-episode.
    pub retries: u64,
    /// Env endpoints lost during the collection, each with the error that ended it.
    pub lost_endpoints: Vec<String>,
}

/// Where demonstrations come from: the embedded sim or a remote env with a server-side scripted expert.
pub enum Source {
    /// The embedded sim, whose scripted expert has a clean/noisy split (DART).
    Sim(Box<dyn SimEnv>),
    /// A remote env through the bridge, with its server's privileged scripted expert.
    Remote(Box<routerlt_bridge::RemoteEnv>),
}

impl Source {
    /// The env to step.
    pub fn env(&mut self) -> &mut dyn Env {
        match self {
            Self::Sim(e) => e.as_mut(),
            Self::Remote(e) => e.as_mut(),
        }
    }

    /// `(label, executed)`: with `dart` the embedded expert's clean action labels the frame while its noisy one
    /// is executed; otherwise both are the (noisy) expert action. A remote expert has no clean/noisy split.
    fn expert_action(&mut self, dart: bool) -> Result<(Vec<f32>, Vec<f32>), EnvError> {
        match self {
            Self::Sim(e) if dart => Ok(e.expert_action_pair()),
            Self::Sim(e) => {
                let a = e.expert_action();
                Ok((a.clone(), a))
            }
            Self::Remote(e) => {
                let a = e.expert_action()?;
                Ok((a.clone(), a))
            }
        }
    }
}

/// Whether `demos` may write `out`, and how the dataset writer must treat what is there: absent, an empty folder,
/// or (with `force`) a dataset (`meta/info.json`). Anything else is a usage error naming the path and what it
/// holds.
pub fn check_out(out: &Path, force: bool) -> anyhow::Result<Existing> {
    let expected = Expected { what: "a dataset (meta/info.json)", shape: Shape::Dataset, flag: "--force" };
    match routerlt_data::check_out_dir(out, &expected, force) {
        Ok(o) => Ok(o.existing()),
        Err(e) => crate::usage_bail!("--out {e}"),
    }
}

/// LeRobot's `robot_type` of datasets recorded from real LIBERO (`--env libero:…`): its robot, a Franka Panda,
/// named as LeRobot's own LIBERO datasets name it.
pub const LIBERO_ROBOT_TYPE: &str = "panda";

/// How episodes of `spec` are stored. `robot_type` is the embodiment, not the task, and phases are indices into
/// [`routerlt_sim::PHASE_VOCABULARY`] whenever the env's phases are all in it (the embedded tasks, LIBERO): a
/// pick-place and a cable dataset then have the same `robot_type` and features, which LeRobot's merge requires.
pub fn dataset_config(spec: &EnvSpec) -> anyhow::Result<DatasetConfig> {
    let mut config = DatasetConfig::from_spec(spec)?;
    if routerlt_sim::EMBODIMENT_TASKS.contains(&spec.name.as_str()) {
        config.robot_type = Some(routerlt_sim::EMBODIMENT.into());
    } else if spec.name.starts_with("libero:") {
        config.robot_type = Some(LIBERO_ROBOT_TYPE.into());
    }
    let vocab = routerlt_sim::PHASE_VOCABULARY;
    if spec.phase_names.iter().all(|p| vocab.contains(&p.as_str())) {
        config = config.with_phase_vocabulary(&vocab)?;
    }
    Ok(config)
}

/// Collect the episodes of `a` into `a.out` from the embedded env of `a.task` (the body of `routerlt demos`,
/// callable from tests and the pipeline).
pub fn collect(a: &DemosStage) -> anyhow::Result<Collected> {
    let existing = check_out(&a.out, a.force)?;
    collect_from(a, embedded_source(a)?, 0, existing)
}

/// The embedded env of `a.task`, at `a`'s image size and expert noise.
pub fn embedded_source(a: &DemosStage) -> anyhow::Result<Source> {
    let sim = SimConfig { image_size: a.image_size, expert_noise: a.noise, ..Default::default() };
    Ok(Source::Sim(a.task.make_env(&sim)?))
}

/// [`collect`] from `source`, whose episodes stop after `max_steps` steps (0: the env's horizon); `existing` is
/// what [`check_out`] found at `a.out`.
pub fn collect_from(
    a: &DemosStage,
    source: Source,
    max_steps: u64,
    existing: Existing,
) -> anyhow::Result<Collected> {
    collect_from_sources(a, vec![source], max_steps, existing)
}

/// [`collect_from`] spread over `sources` (the endpoints of one remote env, all serving one spec), one worker
/// each, through core's [`spread_over_endpoints`].
///
/// The dataset is bitwise the one of a single source: episode `e` keeps its seed from the `ChaCha8Rng(seed)`
/// stream, and episodes are written in episode order (an episode recorded ahead of its turn waits in memory).
/// An episode whose env backend fails (the server died, the connection dropped) restarts from its reset on
/// another source, counted in [`Collected::retries`]; the collection completes while one source lives.
pub fn collect_from_sources(
    a: &DemosStage,
    mut sources: Vec<Source>,
    max_steps: u64,
    existing: Existing,
) -> anyhow::Result<Collected> {
    let Some(first) = sources.first_mut() else { anyhow::bail!("no env to record demonstrations from") };
    let spec = first.env().spec().clone();
    if let Some(i) = sources.iter_mut().position(|s| s.env().spec() != &spec) {
        anyhow::bail!(
            "env source {i} serves {:?}, source 0 {:?} (every source must serve one env)",
            sources[i].env().spec().name,
            spec.name
        );
    }
    let config = dataset_config(&spec)?;
    let writer = DatasetWriter::create(&a.out, config, existing)
        .with_context(|| format!("creating dataset {}", a.out.display()))?;
    let bar = if a.quiet { ProgressBar::hidden() } else { ProgressBar::new(a.episodes as u64) };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} demos [{bar:30}] {pos}/{len} episodes {msg} ({elapsed}, eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    let mut seeds = ChaCha8Rng::seed_from_u64(a.seed);
    let seeds: Vec<u64> = (0..a.episodes).map(|_| seeds.next_u64()).collect();
    let base = ResetOptions { protocol: a.protocol.clone(), ..Default::default() };
    let record = |source: &mut Source, e: usize| {
        record_episode(source, a, &spec, e as u32, seeds[e], &base.for_episode(&a.item, e as u64), max_steps)
    };
    let mut out = Ordered { a, writer, bar, next: 0, ahead: BTreeMap::new(), successes: 0, frames: 0 };
    let mut stats = SpreadStats::default();
    if sources.len() == 1 {
        let source = &mut sources[0];
        for e in 0..seeds.len() {
            out.push(e, record(source, e)?)?;
        }
    } else {
        let n = sources.len();
        let slots = Mutex::new(sources.into_iter().map(Some).collect::<Vec<_>>());
        let take = |w: usize| slots.lock().unwrap()[w].take().context("an env source was taken twice");
        let is_endpoint_failure = |e: &anyhow::Error| {
            e.chain().any(|c| matches!(c.downcast_ref::<EnvError>(), Some(EnvError::Backend(_))))
        };
        stats = spread_over_endpoints(n, seeds.len(), &take, &record, &is_endpoint_failure, &mut |e, ep| {
            out.push(e, ep)
        })
        .map_err(|e| match e {
            SpreadError::Failed { error, .. } => error,
            all_lost => anyhow::anyhow!("{all_lost}"),
        })?;
    }
    let Ordered { writer, bar, successes, .. } = out;
    bar.finish_and_clear();
    if writer.episodes().is_empty() {
        anyhow::bail!("no successful episode among {} (nothing written to {})", a.episodes, a.out.display());
    }
    let dataset = writer.finish().with_context(|| format!("writing dataset {}", a.out.display()))?;
    Ok(Collected {
        run: a.episodes,
        successes,
        dataset,
        retries: stats.retries,
        lost_endpoints: stats.lost_endpoints,
    })
}

/// One step as recorded, owned until its episode is written.
struct Frame {
    observation: Observation,
    label: Vec<f32>,
    reward: f32,
    done: bool,
    privileged_phase: Option<u32>,
}

/// One episode as recorded.
struct Recorded {
    frames: Vec<Frame>,
    success: bool,
}

/// Run episode `e` (reset seed `seed`, options `opts`) with the source's expert, capped at `max_steps` (0: none).
fn record_episode(
    source: &mut Source,
    a: &DemosStage,
    spec: &EnvSpec,
    e: u32,
    seed: u64,
    opts: &ResetOptions,
    max_steps: u64,
) -> anyhow::Result<Recorded> {
    let (mut obs, mut info) =
        source.env().reset(seed, opts).with_context(|| format!("reset of episode {e} (seed {seed})"))?;
    let mut ep = Recorded { frames: Vec::new(), success: false };
    loop {
        let (mut label, mut action) =
            source.expert_action(a.dart).with_context(|| format!("episode {e} step {}", obs.t))?;
        spec.clamp_action(&mut label);
        spec.clamp_action(&mut action);
        let step = source.env().step(&action).with_context(|| format!("episode {e} step {}", obs.t))?;
        let capped = max_steps > 0 && obs.t + 1 >= max_steps;
        let done = step.terminated || step.truncated || capped;
        ep.success |= step.info.stages.success;
        ep.frames.push(Frame {
            observation: obs,
            label,
            reward: step.reward,
            done,
            privileged_phase: info.privileged_phase,
        });
        obs = step.observation;
        info = step.info;
        if done {
            return Ok(ep);
        }
    }
}

/// The dataset writer fed in episode order: an episode that arrives ahead of its turn waits in `ahead`.
struct Ordered<'a> {
    a: &'a DemosStage,
    writer: DatasetWriter,
    bar: ProgressBar,
    next: usize,
    ahead: BTreeMap<usize, Recorded>,
    successes: u32,
    frames: u64,
}

impl Ordered<'_> {
    fn push(&mut self, e: usize, ep: Recorded) -> anyhow::Result<()> {
        self.ahead.insert(e, ep);
        while let Some(ep) = self.ahead.remove(&self.next) {
            for f in &ep.frames {
                self.writer.add_frame(&FrameRecord {
                    observation: &f.observation,
                    action: &f.label,
                    reward: f.reward,
                    done: f.done,
                    privileged_phase: f.privileged_phase,
                    controller: ControllerId::GENERALIST,
                })?;
            }
            self.frames += ep.frames.len() as u64;
            self.successes += u32::from(ep.success);
            if self.a.successes_only && !ep.success {
                self.writer.discard_episode();
            } else {
                self.writer.end_episode(ep.success)?;
            }
            self.next += 1;
            self.bar.inc(1);
            self.bar.set_message(format!("{} frames, success {}/{}", self.frames, self.successes, self.next));
        }
        Ok(())
    }
}
