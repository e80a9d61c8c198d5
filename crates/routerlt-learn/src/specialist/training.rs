//! Stage 3's offline → online loop for one specialist π_k (paper §III-B, §III-F).
//!
//! 1. **Warm-up**: episodes that execute the VLA reference inside π_k's phase window; their chunk transitions
//!    (owned by π_VLA) join the offline buffer, beside any offline transitions the caller supplies (the
//!    demonstrations' phase windows).
//! 2. **Offline fit**: `offline_updates` updates on the offline buffer alone.
//! 3. **Online fine-tuning**: `episodes` episodes in which π_k samples its chunks; every stored owned transition
//!    earns `UTD` critic updates from batches mixing offline and online data, all through the run (a
//!    [`Budget::Updates`] total is spread over the episodes instead). The λ schedules read the fraction of the
//!    online episodes done, so they reach their end values at the end of every run.
//! 4. **Validation and checkpoint choice**: after the offline fit and every `eval_every` online updates, the
//!    actor's deterministic mean runs `eval_episodes` episodes from fixed training-validation reset seeds
//!    ([`VALIDATION_SEED_BASE`] + j, disjoint from the online seeds and from evaluation's held-out seeds from
//!    10¹²). The deployed actor is the best of those points (ties: the later one); `selection.json` says which.
//!    The λ schedules read `online episodes done / episodes` before each episode, so the last episode runs at
//!    (E − 1)/E (the default ramps end at 0.8).
//!
//! Episodes run through core's [`Runtime`] with the caller's selector (privileged for a phase specialist,
//! constant for the full-trajectory ablation), so training and evaluation share Algorithm 1. Everything is
//! resumable: the full state (networks, optimisers, buffers, RNG, counters, curve, validation points) is
//! swapped in as one folder every `checkpoint_every` updates, and a resumed run continues bit for bit.

use super::config::SpecialistConfig;
use super::learner::{Learner, RngState};
use super::online::{EpisodeParts, Mode, PhaseTask, StatsSum, Store, UpdatePlan, run_phase_episode};
use super::policy::RlSpecialist;
use crate::checkpoint::CheckpointError;
use crate::replay::{ReplayBuffer, ReplayError, Transition, sample_mixed};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use routerlt_core::{Env, Generalist, PhaseSelector, ResetOptions, Runtime};
use routerlt_data::{AtomicDir, Existing};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// First reset seed of the training-validation episodes (episode j uses `VALIDATION_SEED_BASE + j`). Online and
/// warm-up episodes use seeds below it ([`TrainerConfig::episode_seed`]), recorded entry states 6·10¹¹ on,
/// held-out evaluation 10¹² on: the four ranges are disjoint for every training seed.
pub const VALIDATION_SEED_BASE: u64 = 500_000_000_000;

/// Online and warm-up reset seeds lie in `[0, ONLINE_SEED_SPAN)`, below the validation seeds.
pub const ONLINE_SEED_SPAN: u64 = VALIDATION_SEED_BASE;

/// [`TrainerConfig::episode_seed`] of a trainer seeded `seed`.
fn online_episode_seed(seed: u64, i: u32) -> u64 {
    seed.wrapping_mul(100_003).wrapping_add(u64::from(i)) % ONLINE_SEED_SPAN
}

/// How many online critic updates the run makes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Budget {
    /// UTD: critic updates per stored owned transition, for every online episode.
    Utd {
        /// The ratio (RLT: 5).
        ratio: f64,
    },
    /// A total of online critic updates, spread over the online episodes: before each episode the ratio is set
    /// to the updates left over the transitions the remaining episodes are expected to store (the mean per
    /// episode so far). The full-trajectory ablation owns every step, so it gets the phase specialist's total
    /// rather than its ratio (the paper's "same interaction and update budgets").
    Updates {
        /// Online critic updates in all.
        total: u64,
    },
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// The trainer's configuration: what [`train`] does, path-free (a stage key hashes it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerConfig {
    /// Online episodes.
    pub episodes: u32,
    /// Warm-up episodes executing the VLA reference (offline data).
    pub warmup_episodes: u32,
    /// Critic updates on the offline buffer alone before online fine-tuning.
    pub offline_updates: u32,
    /// Online update budget.
    pub budget: Budget,
    /// Fraction of each online batch drawn from the offline buffer.
    pub offline_fraction: f32,
    /// Online updates begin once the offline and online buffers together hold this many transitions.
    pub min_buffer: usize,
    /// Online transitions the online buffer must hold before each batch takes its configured online share
    /// (1 − `offline_fraction`); until then a batch samples every stored transition uniformly, so the first few
    /// online transitions are not each drawn into half of hundreds of batches. 0 (the default): the configured
    /// share from the first online transition.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub online_mix_min: usize,
    /// T_own: warm-up and online episodes are truncated once π_k has owned this many steps
    /// ([`PhaseTask::owned_step_limit`]); validation is not. `None` (the default, left out of the stage key):
    /// every episode runs to phase exit or the env's end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub owned_step_limit: Option<u32>,
    /// Δ_b, the transition anchor stride.
    pub anchor_stride: usize,
    /// Save the resumable state every N critic updates (checked at episode ends).
    pub checkpoint_every: u64,
    /// Validate every N online critic updates (checked at episode ends; 0: only after the offline fit and at
    /// the end).
    pub eval_every: u64,
    /// Validation episodes per point (0: no validation, the final actor is deployed).
    pub eval_episodes: u32,
    /// Capacity of each replay buffer.
    pub buffer_capacity: usize,
    /// Task variants taken in turn, episode by episode (empty: the env's choice per seed).
    pub items: Vec<String>,
    /// The share of warm-up, online and validation episodes that start from the task's entry state
    /// ([`PhaseTask::reset`]'s `entry_state`); the others start from a full reset, and the generalist hands the
    /// phase over in a state of its own making (beyond the paper): a specialist that practises only from a
    /// standardized entry (cable's π₂: the expert's centred grasp) never sees the grasps the generalist hands it.
    /// Spread evenly within each task variant's episodes ([`TrainerConfig::episode_reset`]); warm-up and online
    /// episodes count as one sequence (as their seeds and items do), validation as another. `None` (the default,
    /// left out of the stage key): every episode starts from it. Measured on cable π₂: BENCHMARKS.md §4, "π₂
    /// practised from the generalist's own handovers too" (the default stays).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub entry_fraction: Option<f32>,
    /// Seed of the online episodes and the trainer's RNG.
    pub seed: u64,
}

/// Whether episode `i` of a sequence starts from the entry state when a share `f` of them does: episode `i`
/// does when ⌊(i + 1)·f⌋ > ⌊i·f⌋, so that every prefix of the sequence holds its share (f = ½ alternates, a full
/// reset first) and the choice depends on the index alone (a resumed run makes the same one).
pub fn takes_entry_state(i: u64, f: f32) -> bool {
    let f = f64::from(f);
    ((i + 1) as f64 * f).floor() > (i as f64 * f).floor()
}

impl TrainerConfig {
    /// The reset options of episode `i` of a sequence (warm-up and online, or validation) under `base`: its task
    /// variant ([`ResetOptions::for_episode`]: item `i mod n`) and, with [`TrainerConfig::entry_fraction`], a full
    /// reset instead of the entry state where [`takes_entry_state`] says so. The share is taken within each item's
    /// own episodes (index `i div n`): on the episode index itself, two items at ½ would put one item always at
    /// the entry and the other never.
    pub fn episode_reset(&self, base: &ResetOptions, i: u64) -> ResetOptions {
        let mut o = base.for_episode(&self.items, i);
        let per_item = i / self.items.len().max(1) as u64;
        if let Some(f) = self.entry_fraction
            && !takes_entry_state(per_item, f)
        {
            o.entry_state = None;
        }
        o
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |f: &str, why: String| Err(TrainError::Config(format!("{f}: {why}")));
        match self.budget {
            Budget::Utd { ratio } if !(ratio.is_finite() && (0.0..=1000.0).contains(&ratio)) => {
                return bad("budget.ratio", format!("{ratio} is not in [0, 1000]"));
            }
            _ => {}
        }
        if !(0.0..=1.0).contains(&self.offline_fraction) {
            return bad("offline_fraction", format!("{} is not in [0, 1]", self.offline_fraction));
        }
        if self.anchor_stride == 0 {
            return bad("anchor_stride", "Δ_b must be ≥ 1".into());
        }
        if self.buffer_capacity == 0 || self.buffer_capacity > 10_000_000 {
            return bad("buffer_capacity", format!("{} is not in 1..=10000000", self.buffer_capacity));
        }
        if self.checkpoint_every == 0 {
            return bad("checkpoint_every", "must be ≥ 1".into());
        }
        if self.owned_step_limit == Some(0) {
            return bad("owned_step_limit", "must be ≥ 1 (leave it unset for no limit)".into());
        }
        if let Some(f) = self.entry_fraction
            && !(0.0..=1.0).contains(&f)
        {
            return bad("entry_fraction", format!("{f} is not in [0, 1]"));
        }
        Ok(())
    }

    /// Reset seed of online (or warm-up) episode `i`: `(seed · 100003 + i) mod 5·10¹¹`. The reduction keeps a large
    /// trainer seed (a reproduction's training seed 10 derives one near 10⁷, whose product reaches 10¹²) off the
    /// validation, entry and held-out seeds; below it (every seed of a reproduction's training seeds 0–4) the
    /// seeds are the plain product, so their runs are unchanged.
    pub fn episode_seed(&self, i: u32) -> u64 {
        online_episode_seed(self.seed, i)
    }
}

/// A failure of the trainer; every variant names what failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A bad trainer configuration (the field is named).
    #[error("invalid trainer config: {0}")]
    Config(String),
    /// A bad specialist configuration ([`crate::Error::InvalidSpecialistConfig`]), a failed episode (env, runtime
    /// or generalist: [`crate::Error::Rollout`]), or a learner state that could not be saved or restored
    /// ([`crate::Error::File`]).
    #[error(transparent)]
    Learn(#[from] crate::Error),
    /// A replay buffer could not be saved, restored or filled.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// The deployable actor could not be written.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// `--resume` cannot continue this run (the reason is given).
    #[error("cannot resume: {0}")]
    Resume(String),
    /// A fresh run would replace an existing training state.
    #[error("{0} holds the state of an earlier run: resume it, or start over explicitly (force)")]
    Exists(PathBuf),
    /// A file operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A JSON file could not be read or written.
    #[error("{path}: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io { path: path.to_path_buf(), source }
}

/// f64 fields that are NaN when undefined (no update, no transition): JSON has no NaN, so they are written as
/// `null` and read back as NaN — a resumed run must read the curve its checkpoint wrote.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() { s.serialize_some(v) } else { s.serialize_none() }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// One online episode of the learning curve, with the diagnostics of the updates made during it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    /// Online episode index (0-based).
    pub episode: u32,
    /// Phase (or task) success of that episode.
    pub success: bool,
    /// Env steps of the episode.
    pub steps: u64,
    /// Steps the specialist owned.
    pub owned_steps: u64,
    /// Transitions stored during the episode.
    pub transitions: u64,
    /// Critic updates done so far (offline fit included).
    pub updates: u64,
    /// Critic updates during this episode per transition it stored (NaN without transitions).
    #[serde(with = "nan_as_null")]
    pub realized_utd: f64,
    /// Mean critic loss of this episode's updates.
    #[serde(with = "nan_as_null")]
    pub critic_loss: f64,
    /// Mean Q_1(s, a) on this episode's batches.
    #[serde(with = "nan_as_null")]
    pub q_mean: f64,
    /// Mean Q_1(s, â) of the actor's chunks.
    #[serde(with = "nan_as_null")]
    pub actor_q: f64,
    /// Mean ‖μ − ã‖² / (C·d_a) of the actor's chunks against the true reference.
    #[serde(with = "nan_as_null")]
    pub actor_deviation: f64,
    /// Mean L_Δ(â).
    #[serde(with = "nan_as_null")]
    pub actor_smoothness: f64,
    /// Mean actor loss.
    #[serde(with = "nan_as_null")]
    pub actor_loss: f64,
    /// λ_Q of the episode's last actor update.
    pub lambda_q: f32,
    /// λ_ref of the episode's last actor update.
    pub lambda_ref: f32,
    /// Validation success rate measured after this episode, if a validation point fell here.
    pub val_success: Option<f64>,
}

/// The header of `curve.csv`.
pub const CURVE_HEADER: &str = "episode,success,steps,owned_steps,transitions,updates,realized_utd,critic_loss,\
q_mean,actor_q,actor_deviation,actor_smoothness,actor_loss,lambda_q,lambda_ref,val_success,success_rate_20";

/// `curve.csv`: one line per online episode (NaN and missing values as empty cells).
pub fn curve_csv(rows: &[CurveRow]) -> String {
    let mut csv = String::from(CURVE_HEADER);
    csv.push('\n');
    let f = |v: f64| if v.is_finite() { format!("{v:.6}") } else { String::new() };
    for (i, r) in rows.iter().enumerate() {
        let w = &rows[i.saturating_sub(19)..=i];
        let rate = w.iter().filter(|r| r.success).count() as f64 / w.len() as f64;
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{:.4}",
            r.episode,
            u8::from(r.success),
            r.steps,
            r.owned_steps,
            r.transitions,
            r.updates,
            f(r.realized_utd),
            f(r.critic_loss),
            f(r.q_mean),
            f(r.actor_q),
            f(r.actor_deviation),
            f(r.actor_smoothness),
            f(r.actor_loss),
            r.lambda_q,
            r.lambda_ref,
            r.val_success.map_or(String::new(), f),
            rate
        );
    }
    csv
}

/// One validation point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValidationPoint {
    /// Online episodes done when it was measured (0: after the offline fit).
    pub online_episodes: u32,
    /// Critic updates done (offline fit included).
    pub updates: u64,
    /// Successful validation episodes.
    pub successes: u32,
    /// Validation episodes.
    pub episodes: u32,
}

impl ValidationPoint {
    /// The success rate.
    pub fn rate(&self) -> f64 {
        if self.episodes == 0 { 0.0 } else { f64::from(self.successes) / f64::from(self.episodes) }
    }
}

/// Which actor was deployed and why: `selection.json` in the deployable folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    /// The validation reset seeds (`first`, count).
    pub validation_seeds: (u64, u32),
    /// Every point measured, in order.
    pub points: Vec<ValidationPoint>,
    /// The deployed point (the best validation success; ties: the later); `None` without validation, when the
    /// final actor is deployed.
    pub chosen: Option<ValidationPoint>,
}

/// Counters, curve and validation state persisted with every checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Progress {
    /// The configuration the run was started with (a resume must match it).
    trainer: TrainerConfig,
    warmup_done: u32,
    offline_done: bool,
    online_done: u32,
    /// Critic updates in all (offline fit included).
    updates: u64,
    /// Online critic updates.
    online_updates: u64,
    /// Transitions stored online.
    online_transitions: u64,
    /// Transitions stored per episode in warm-up (the first estimate for a [`Budget::Updates`] plan).
    warmup_transitions: u64,
    /// Fractional update credit carried between episodes.
    credit: f64,
    /// Online updates at which the next validation point falls.
    next_eval: u64,
    rng: RngState,
    curve: Vec<CurveRow>,
    points: Vec<ValidationPoint>,
    chosen: Option<ValidationPoint>,
    wall_s: f64,
}

/// What a training run produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    /// Online episodes and their successes.
    pub episodes: u32,
    /// Successful online episodes.
    pub successes: u32,
    /// Critic updates in all, and online.
    pub updates: u64,
    /// Online critic updates.
    pub online_updates: u64,
    /// Online updates per stored online transition over the whole run.
    pub realized_utd: f64,
    /// The deployed validation point.
    pub chosen: Option<ValidationPoint>,
    /// Wall seconds of training (all invocations).
    pub wall_s: f64,
}

/// Where a run writes.
#[derive(Clone, Debug)]
pub struct TrainDirs {
    /// The deployable actor (`model.safetensors`, `config.json`, `selection.json`).
    pub out: PathBuf,
    /// The resumable state and the curve (`state/`, `curve.csv`).
    pub train: PathBuf,
}

/// What happens around the loop: progress display and figures belong to the caller.
pub trait Observer {
    /// An episode ended (`phase` is "warm-up", "online" or "validation"); `done`/`total` count warm-up and
    /// online episodes.
    fn episode(&mut self, phase: &str, done: u64, total: u64, message: &str);
    /// The curve was written (`curve.csv` in `dirs.train`); draw it if you like.
    fn curve(&mut self, _dirs: &TrainDirs, _rows: &[CurveRow]) {}
}

/// An [`Observer`] that shows nothing.
pub struct Quiet;

impl Observer for Quiet {
    fn episode(&mut self, _: &str, _: u64, _: u64, _: &str) {}
}

/// What [`train`] runs episodes with.
pub struct Scene<'a> {
    /// The env.
    pub env: &'a mut dyn Env,
    /// The runtime, configured with the protocol (C_VLA, C, Δ_r) the specialist will be deployed under.
    pub rt: &'a mut Runtime,
    /// The frozen generalist.
    pub generalist: &'a mut dyn Generalist,
    /// Privileged selector (phase specialist) or a constant one (full trajectory).
    pub selector: &'a mut dyn PhaseSelector,
    /// Where the learner's networks live and train, a fresh one's or a resumed one's.
    pub device: &'a burn::tensor::Device,
}

const STATE: &str = "state";

/// Train π_k. `offline_extra` are offline transitions beyond the warm-up's (e.g. demonstrations' phase windows).
/// With `resume`, continue the run in `dirs.train/state` (its trainer and specialist configs must equal these);
/// without it, an existing state is an error unless `force`, which starts over.
#[allow(clippy::too_many_arguments)]
pub fn train(
    cfg: &TrainerConfig,
    spec: SpecialistConfig,
    task: &PhaseTask,
    scene: Scene<'_>,
    offline_extra: Vec<Transition>,
    dirs: &TrainDirs,
    resume: bool,
    force: bool,
    observer: &mut dyn Observer,
) -> Result<TrainSummary, TrainError> {
    cfg.validate()?;
    spec.validate()?;
    let Scene { env, rt, generalist, selector, device } = scene;
    if rt.config().c_spec != spec.chunk_len {
        return Err(TrainError::Config(format!(
            "the runtime's C = {} differs from the specialist's chunk_len {}",
            rt.config().c_spec,
            spec.chunk_len
        )));
    }
    std::fs::create_dir_all(&dirs.train).map_err(io(&dirs.train))?;
    remove_stale_temps(&dirs.train)?;
    let (mut learner, mut offline, mut online, mut progress) = if resume {
        load_checkpoint(&dirs.train, cfg, &spec, device)?
    } else {
        for p in state_candidates(&dirs.train)? {
            if p.exists() {
                if !force {
                    return Err(TrainError::Exists(p));
                }
                std::fs::remove_dir_all(&p).map_err(io(&p))?;
            }
        }
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x0123_4567_89ab_cdef);
        let mk = || ReplayBuffer::new(spec.state_dim(), spec.chunk_len, spec.action_dim, cfg.buffer_capacity);
        let mut offline = mk();
        for t in offline_extra {
            offline.push(t)?;
        }
        (
            Learner::new(spec.clone(), device)?,
            offline,
            mk(),
            Progress {
                trainer: cfg.clone(),
                warmup_done: 0,
                offline_done: false,
                online_done: 0,
                updates: 0,
                online_updates: 0,
                online_transitions: 0,
                warmup_transitions: 0,
                credit: 0.0,
                next_eval: cfg.eval_every,
                rng: RngState::of(&rng),
                curve: vec![],
                points: vec![],
                chosen: None,
                wall_s: 0.0,
            },
        )
    };
    let mut rng = progress.rng.restore();
    let started = std::time::Instant::now();
    if !resume {
        // The first checkpoint: a kill before the first warm-up episode ends can be resumed too.
        progress.rng = RngState::of(&rng);
        save_checkpoint(&dirs.train, &learner, &offline, &online, &progress)?;
    }
    let wall0 = progress.wall_s;
    let total = u64::from(cfg.warmup_episodes + cfg.episodes);
    let mut sink: Vec<Transition> = Vec::new();
    let episode_task = |i: u32| PhaseTask {
        reset: cfg.episode_reset(&task.reset, u64::from(i)),
        owned_step_limit: cfg.owned_step_limit.map(u64::from),
        ..task.clone()
    };
    let save = |learner: &Learner, off: &ReplayBuffer, on: &ReplayBuffer, p: &mut Progress, rng: &ChaCha8Rng| {
        p.rng = RngState::of(rng);
        p.wall_s = wall0 + started.elapsed().as_secs_f64();
        save_checkpoint(&dirs.train, learner, off, on, p)
    };
    let mut no_credit = 0.0;

    // ---- 1. Warm-up: the VLA reference inside π_k's window; transitions join the offline buffer.
    while progress.warmup_done < cfg.warmup_episodes {
        let scratch = ReplayBuffer::new(spec.state_dim(), spec.chunk_len, spec.action_dim, 1);
        let mut scratch_on = scratch.clone();
        let out = run_phase_episode(
            EpisodeParts {
                env: &mut *env,
                rt: &mut *rt,
                generalist: &mut *generalist,
                selector: &mut *selector,
                learner: &mut learner,
                rng: &mut rng,
                offline: &scratch,
                online: &mut scratch_on,
                credit: &mut no_credit,
            },
            &episode_task(progress.warmup_done),
            Mode::Reference,
            cfg.anchor_stride,
            cfg.episode_seed(progress.warmup_done),
            UpdatePlan::NONE,
            Store::Offline,
            &mut sink,
        )?;
        progress.warmup_transitions += sink.len() as u64;
        for t in sink.drain(..) {
            offline.push(t)?;
        }
        progress.warmup_done += 1;
        // A kill during warm-up resumes at the next warm-up episode (the buffers are small then).
        save(&learner, &offline, &online, &mut progress, &rng)?;
        observer.episode(
            "warm-up",
            u64::from(progress.warmup_done),
            total,
            &format!("VLA reference phase success {}", u8::from(out.success)),
        );
    }

    // ---- 2. Offline fit, then the first validation point (the offline actor).
    if !progress.offline_done {
        if !offline.is_empty() {
            let empty = ReplayBuffer::new(spec.state_dim(), spec.chunk_len, spec.action_dim, 1);
            learner.set_progress(0.0);
            for _ in 0..cfg.offline_updates {
                let b = sample_mixed(
                    &offline,
                    &empty,
                    1.0,
                    spec.batch_size,
                    &mut rng,
                    spec.gamma,
                    &spec.action_low,
                    &spec.action_high,
                );
                learner.update(&b);
                progress.updates += 1;
            }
        }
        progress.offline_done = true;
        validate(cfg, &spec, task, env, rt, generalist, selector, &mut learner, &mut progress, dirs, observer)?;
        save(&learner, &offline, &online, &mut progress, &rng)?;
    }

    // ---- 3. Online fine-tuning.
    let mut last_ckpt = progress.updates;
    while progress.online_done < cfg.episodes {
        let utd = match cfg.budget {
            Budget::Utd { ratio } => ratio,
            Budget::Updates { total } => {
                let left_updates = total.saturating_sub(progress.online_updates) as f64;
                let left_eps = f64::from(cfg.episodes - progress.online_done);
                let per_episode = if progress.online_done > 0 {
                    progress.online_transitions as f64 / f64::from(progress.online_done)
                } else {
                    progress.warmup_transitions as f64 / f64::from(cfg.warmup_episodes.max(1))
                };
                if per_episode > 0.0 { left_updates / (left_eps * per_episode) } else { 0.0 }
            }
        };
        learner.set_progress(progress.online_done as f32 / cfg.episodes.max(1) as f32);
        let i = cfg.warmup_episodes + progress.online_done;
        let out = run_phase_episode(
            EpisodeParts {
                env: &mut *env,
                rt: &mut *rt,
                generalist: &mut *generalist,
                selector: &mut *selector,
                learner: &mut learner,
                rng: &mut rng,
                offline: &offline,
                online: &mut online,
                credit: &mut progress.credit,
            },
            &episode_task(i),
            Mode::Explore,
            cfg.anchor_stride,
            cfg.episode_seed(i),
            UpdatePlan {
                utd,
                offline_fraction: cfg.offline_fraction,
                min_buffer: cfg.min_buffer,
                online_mix_min: cfg.online_mix_min,
            },
            Store::Online,
            &mut sink,
        )?;
        progress.updates += out.updates;
        progress.online_updates += out.updates;
        progress.online_transitions += out.transitions as u64;
        progress.curve.push(curve_row(progress.online_done, &out, progress.updates, learner.lambdas()));
        progress.online_done += 1;
        let recent = progress.curve.iter().rev().take(20).filter(|r| r.success).count();
        observer.episode(
            "online",
            u64::from(cfg.warmup_episodes + progress.online_done),
            total,
            &format!(
                "success {recent}/{} (last 20), {} updates, UTD {:.2}, Q {:.3}, dev {:.4}",
                progress.curve.len().min(20),
                progress.updates,
                progress.online_updates as f64 / progress.online_transitions.max(1) as f64,
                out.stats.per_update(out.stats.q_mean),
                out.stats.per_actor_update(out.stats.actor_deviation),
            ),
        );
        let last = progress.online_done == cfg.episodes;
        if last || (cfg.eval_every > 0 && progress.online_updates >= progress.next_eval) {
            while cfg.eval_every > 0 && progress.next_eval <= progress.online_updates {
                progress.next_eval += cfg.eval_every;
            }
            validate(cfg, &spec, task, env, rt, generalist, selector, &mut learner, &mut progress, dirs, observer)?;
        }
        if last || progress.updates - last_ckpt >= cfg.checkpoint_every {
            save(&learner, &offline, &online, &mut progress, &rng)?;
            write_curve(dirs, &progress.curve, observer)?;
            last_ckpt = progress.updates;
        }
    }
    if cfg.episodes == 0 {
        write_curve(dirs, &progress.curve, observer)?;
    }
    // Without validation the final actor is the deployed one.
    if cfg.eval_episodes == 0 {
        deployable(&spec, &mut learner).save(&dirs.out)?;
        write_selection(cfg, dirs, &progress)?;
    }
    let successes = progress.curve.iter().filter(|r| r.success).count() as u32;
    let summary = TrainSummary {
        episodes: progress.online_done,
        successes,
        updates: progress.updates,
        online_updates: progress.online_updates,
        realized_utd: progress.online_updates as f64 / progress.online_transitions.max(1) as f64,
        chosen: progress.chosen.clone(),
        wall_s: progress.wall_s,
    };
    let path = dirs.train.join(SUMMARY);
    let text = serde_json::to_string_pretty(&summary)
        .map_err(|e| TrainError::Json { path: path.clone(), message: e.to_string() })?;
    super::atomic_write(&path, text.as_bytes()).map_err(io(&path))?;
    Ok(summary)
}

/// `summary.json` in the training folder: the [`TrainSummary`] of the finished run.
pub const SUMMARY: &str = "summary.json";

/// The summary a finished run wrote into `train_dir`.
pub fn read_summary(train_dir: &Path) -> Result<TrainSummary, TrainError> {
    let path = train_dir.join(SUMMARY);
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    serde_json::from_slice(&bytes).map_err(|e| TrainError::Json { path, message: e.to_string() })
}

fn curve_row(episode: u32, out: &super::online::EpisodeOutcome, updates: u64, lambdas: (f32, f32)) -> CurveRow {
    let s: &StatsSum = &out.stats;
    // An episode without an actor update (no stored transition) shows the schedule's current values.
    let (lambda_q, lambda_ref) = if s.actor_updates > 0 { (s.lambda_q, s.lambda_ref) } else { lambdas };
    CurveRow {
        episode,
        success: out.success,
        steps: out.steps,
        owned_steps: out.owned_steps,
        transitions: out.transitions as u64,
        updates,
        realized_utd: if out.transitions == 0 { f64::NAN } else { out.updates as f64 / out.transitions as f64 },
        critic_loss: s.per_update(s.critic_loss),
        q_mean: s.per_update(s.q_mean),
        actor_q: s.per_actor_update(s.actor_q),
        actor_deviation: s.per_actor_update(s.actor_deviation),
        actor_smoothness: s.per_actor_update(s.actor_smoothness),
        actor_loss: s.per_actor_update(s.actor_loss),
        lambda_q,
        lambda_ref,
        val_success: None,
    }
}

/// Run the validation episodes with the actor's mean; record the point, and deploy the actor when it is the best
/// so far (ties: the later).
#[allow(clippy::too_many_arguments)]
fn validate(
    cfg: &TrainerConfig,
    spec: &SpecialistConfig,
    task: &PhaseTask,
    env: &mut dyn Env,
    rt: &mut Runtime,
    generalist: &mut dyn Generalist,
    selector: &mut dyn PhaseSelector,
    learner: &mut Learner,
    progress: &mut Progress,
    dirs: &TrainDirs,
    observer: &mut dyn Observer,
) -> Result<(), TrainError> {
    if cfg.eval_episodes == 0 {
        return Ok(());
    }
    // Validation draws nothing from the trainer's RNG (the mean acts; nothing is sampled), so training is the
    // same with or without it.
    let mut scratch_rng = ChaCha8Rng::seed_from_u64(0);
    let scratch = ReplayBuffer::new(spec.state_dim(), spec.chunk_len, spec.action_dim, 1);
    let mut scratch_on = scratch.clone();
    let mut sink = Vec::new();
    let mut no_credit = 0.0;
    let mut successes = 0;
    for j in 0..cfg.eval_episodes {
        let t = PhaseTask {
            reset: cfg.episode_reset(&task.reset, u64::from(j)),
            owned_step_limit: None,
            ..task.clone()
        };
        let out = run_phase_episode(
            EpisodeParts {
                env: &mut *env,
                rt: &mut *rt,
                generalist: &mut *generalist,
                selector: &mut *selector,
                learner: &mut *learner,
                rng: &mut scratch_rng,
                offline: &scratch,
                online: &mut scratch_on,
                credit: &mut no_credit,
            },
            &t,
            Mode::Eval,
            cfg.anchor_stride,
            VALIDATION_SEED_BASE + u64::from(j),
            UpdatePlan::NONE,
            Store::Discard,
            &mut sink,
        )?;
        successes += u32::from(out.success);
    }
    let point = ValidationPoint {
        online_episodes: progress.online_done,
        updates: progress.updates,
        successes,
        episodes: cfg.eval_episodes,
    };
    if let Some(row) = progress.curve.last_mut()
        && progress.online_done > 0
    {
        row.val_success = Some(point.rate());
    }
    observer.episode(
        "validation",
        u64::from(cfg.warmup_episodes + progress.online_done),
        u64::from(cfg.warmup_episodes + cfg.episodes),
        &format!("validation {successes}/{} after {} updates", cfg.eval_episodes, progress.updates),
    );
    progress.points.push(point.clone());
    if progress.chosen.as_ref().is_none_or(|c| point.successes >= c.successes) {
        deployable(spec, learner).save(&dirs.out)?;
        progress.chosen = Some(point);
    }
    write_selection(cfg, dirs, progress)
}

/// The specialist as deployed from the learner's current networks: the actor, and the critics when they
/// re-rank its chunk (`select_candidates`).
fn deployable(spec: &SpecialistConfig, learner: &mut Learner) -> RlSpecialist {
    let me = RlSpecialist::new(spec.clone(), learner.actor_snapshot());
    if spec.select_candidates > 0 { me.with_critic(learner.critic_snapshot()) } else { me }
}

fn write_selection(cfg: &TrainerConfig, dirs: &TrainDirs, progress: &Progress) -> Result<(), TrainError> {
    let sel = Selection {
        validation_seeds: (VALIDATION_SEED_BASE, cfg.eval_episodes),
        points: progress.points.clone(),
        chosen: progress.chosen.clone(),
    };
    let path = dirs.out.join("selection.json");
    let text = serde_json::to_string_pretty(&sel)
        .map_err(|e| TrainError::Json { path: path.clone(), message: e.to_string() })?;
    if dirs.out.exists() {
        super::atomic_write(&path, text.as_bytes()).map_err(io(&path))?;
    }
    Ok(())
}

fn write_curve(dirs: &TrainDirs, rows: &[CurveRow], observer: &mut dyn Observer) -> Result<(), TrainError> {
    let path = dirs.train.join("curve.csv");
    super::atomic_write(&path, curve_csv(rows).as_bytes()).map_err(io(&path))?;
    observer.curve(dirs, rows);
    Ok(())
}

/// Remove the temporaries a killed run left behind: `state.tmp-*` (and `.state.tmp-*` of older runs) are never
/// read. A moved-aside `state.old-*` may be the last whole state; the next checkpoint's commit clears it.
fn remove_stale_temps(train_dir: &Path) -> Result<(), TrainError> {
    for e in std::fs::read_dir(train_dir).map_err(io(train_dir))? {
        let e = e.map_err(io(train_dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with(&format!("{STATE}.tmp-")) || name.starts_with(&format!(".{STATE}.tmp-")) {
            let p = e.path();
            std::fs::remove_dir_all(&p).map_err(io(&p))?;
        }
    }
    Ok(())
}

fn save_checkpoint(
    train_dir: &Path,
    learner: &Learner,
    offline: &ReplayBuffer,
    online: &ReplayBuffer,
    progress: &Progress,
) -> Result<(), TrainError> {
    // The one atomic directory commit of the workspace (data's `AtomicDir`, as checkpoints and datasets use): the
    // state is written under `state.tmp-*` and swapped in. A kill -9 between the swap's two renames leaves the
    // previous state complete as `state.old-*`, which `load_checkpoint` falls back to: never a mix of two states.
    let cur = train_dir.join(STATE);
    let out = AtomicDir::begin(&cur).map_err(io(&cur))?;
    let tmp = out.path();
    learner.save_state(tmp)?;
    offline.save(&tmp.join("offline.bin"))?;
    online.save(&tmp.join("online.bin"))?;
    let pj = tmp.join("progress.json");
    let text = serde_json::to_string_pretty(progress)
        .map_err(|e| TrainError::Json { path: pj.clone(), message: e.to_string() })?;
    super::atomic_write(&pj, text.as_bytes()).map_err(io(&pj))?;
    out.commit(Existing::Replace).map_err(io(&cur))?;
    // States a killed swap moved aside are older than the one just committed.
    for p in state_candidates(train_dir)?.into_iter().skip(1) {
        std::fs::remove_dir_all(&p).map_err(io(&p))?;
    }
    Ok(())
}

/// The folders a previous state may sit in: `state` itself, then the states a swap moved aside (`state.old-*`,
/// and `state.old` of runs written before the swap was data's `AtomicDir`), newest first.
fn state_candidates(train_dir: &Path) -> Result<Vec<PathBuf>, TrainError> {
    let mut aside = Vec::new();
    for e in std::fs::read_dir(train_dir).map_err(io(train_dir))? {
        let e = e.map_err(io(train_dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name == format!("{STATE}.old") || name.starts_with(&format!("{STATE}.old-")) {
            let modified = e.metadata().and_then(|m| m.modified()).map_err(io(&e.path()))?;
            aside.push((modified, e.path()));
        }
    }
    aside.sort_by_key(|a| std::cmp::Reverse(a.0));
    Ok(std::iter::once(train_dir.join(STATE)).chain(aside.into_iter().map(|(_, p)| p)).collect())
}

fn load_checkpoint(
    train_dir: &Path,
    cfg: &TrainerConfig,
    spec: &SpecialistConfig,
    device: &burn::tensor::Device,
) -> Result<(Learner, ReplayBuffer, ReplayBuffer, Progress), TrainError> {
    let candidates = state_candidates(train_dir)?;
    let dir = candidates.iter().find(|d| d.join("progress.json").exists()).unwrap_or(&candidates[0]).clone();
    let pj = dir.join("progress.json");
    let bytes =
        std::fs::read(&pj).map_err(|e| TrainError::Resume(format!("no checkpoint at {}: {e}", pj.display())))?;
    let progress: Progress = serde_json::from_slice(&bytes)
        .map_err(|e| TrainError::Json { path: pj.clone(), message: e.to_string() })?;
    if progress.trainer != *cfg {
        let a = serde_json::to_value(&progress.trainer).unwrap_or_default();
        let b = serde_json::to_value(cfg).unwrap_or_default();
        // Either side's keys: a field only the new config sets (an option left out when unset) differs too.
        let differs = |x: &serde_json::Value, y: &serde_json::Value| {
            x.as_object().and_then(|x| x.iter().find(|(k, v)| y.get(k.as_str()) != Some(v)).map(|(k, _)| k.clone()))
        };
        let field = differs(&a, &b).or_else(|| differs(&b, &a)).unwrap_or_else(|| "?".into());
        return Err(TrainError::Resume(format!(
            "{} was started with a different trainer config (field `{field}` differs)",
            pj.display()
        )));
    }
    let learner = Learner::load_state(spec.clone(), &dir, device)?;
    let (ds, c, da) = (spec.state_dim(), spec.chunk_len, spec.action_dim);
    let offline = ReplayBuffer::load(&dir.join("offline.bin"), ds, c, da)?;
    let online = ReplayBuffer::load(&dir.join("online.bin"), ds, c, da)?;
    Ok((learner, offline, online, progress))
}

/// The curve of a training folder, for figures and reports: `curve.csv` parsed by column name.
pub fn read_curve_column(train_dir: &Path, column: &str) -> Option<Vec<Option<f64>>> {
    let text = std::fs::read_to_string(train_dir.join("curve.csv")).ok()?;
    let mut lines = text.lines();
    let idx = lines.next()?.split(',').position(|h| h == column)?;
    Some(lines.map(|l| l.split(',').nth(idx).and_then(|v| v.parse::<f64>().ok())).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn online_seeds_stay_off_the_validation_and_held_out_seeds_for_any_training_seed() {
        for seed in [0, 31_676, 4_999_969, 5_000_000, 10_000_000, 10_031_706, u64::MAX] {
            for i in [0, 1, 219, u32::MAX] {
                let s = online_episode_seed(seed, i);
                assert!(s < ONLINE_SEED_SPAN, "seed {seed} episode {i}: {s}");
            }
        }
        assert_eq!(online_episode_seed(31_676, 3), 31_676 * 100_003 + 3, "small seeds keep their episodes");
        // Training seed 4's pickup specialist (stage_seed(4, 4) = 4_031_688) keeps its episodes too.
        assert_eq!(online_episode_seed(4_031_688, 0), 4_031_688 * 100_003);
    }

    proptest::proptest! {
        /// Every prefix of a sequence holds its share of entry-state episodes, to within one.
        #[test]
        fn every_prefix_holds_the_entry_share(f in 0.0f32..=1.0, n in 0u64..400) {
            let taken = (0..n).filter(|&i| takes_entry_state(i, f)).count() as f64;
            let share = n as f64 * f64::from(f);
            proptest::prop_assert!((taken - share).abs() < 1.0 + 1e-9, "{taken} of {n} at {f}");
        }
    }

    #[test]
    fn the_entry_share_alternates_at_a_half_and_is_all_or_nothing_at_the_ends() {
        let at = |f: f32| (0..6).map(|i| takes_entry_state(i, f)).collect::<Vec<_>>();
        assert_eq!(at(0.5), [false, true, false, true, false, true], "a full reset first");
        assert!(at(1.0).iter().all(|&t| t));
        assert!(at(0.0).iter().all(|&t| !t));
        assert_eq!(at(0.25), [false, false, false, true, false, false]);
    }

    #[test]
    fn episode_reset_drops_the_entry_state_off_its_share_and_keeps_the_item() {
        let mut cfg = TrainerConfig {
            episodes: 4,
            warmup_episodes: 0,
            offline_updates: 0,
            budget: Budget::Utd { ratio: 5.0 },
            offline_fraction: 0.5,
            min_buffer: 1,
            online_mix_min: 0,
            owned_step_limit: None,
            anchor_stride: 2,
            checkpoint_every: 10,
            eval_every: 0,
            eval_episodes: 0,
            buffer_capacity: 10,
            items: vec!["a".into(), "b".into()],
            entry_fraction: None,
            seed: 0,
        };
        let base = ResetOptions { entry_state: Some("insertion".into()), ..ResetOptions::default() };
        let entries = |cfg: &TrainerConfig| {
            (0..4).map(|i| cfg.episode_reset(&base, i)).map(|o| (o.entry_state, o.task)).collect::<Vec<_>>()
        };
        let e = |s: &str| Some(s.to_string());
        assert_eq!(
            entries(&cfg),
            [
                (e("insertion"), e("a")),
                (e("insertion"), e("b")),
                (e("insertion"), e("a")),
                (e("insertion"), e("b"))
            ],
            "unset: every episode from the entry state"
        );
        cfg.entry_fraction = Some(0.5);
        assert_eq!(
            entries(&cfg),
            [(None, e("a")), (None, e("b")), (e("insertion"), e("a")), (e("insertion"), e("b"))],
            "each item gets both kinds of start"
        );
        cfg.items.clear();
        assert_eq!(entries(&cfg).iter().map(|(s, _)| s.is_some()).collect::<Vec<_>>(), [false, true, false, true]);
        cfg.items = vec!["a".into(), "b".into(), "c".into()];
        cfg.entry_fraction = Some(1.0 / 3.0);
        for item in ["a", "b", "c"] {
            let starts = (0..9)
                .map(|i| cfg.episode_reset(&base, i))
                .filter(|o| o.task.as_deref() == Some(item) && o.entry_state.is_some())
                .count();
            assert_eq!(starts, 1, "item {item}: one entry start in its three episodes");
        }
        cfg.entry_fraction = Some(0.5);
        assert!(cfg.validate().is_ok());
        cfg.entry_fraction = Some(1.5);
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("entry_fraction: 1.5 is not in [0, 1]"), "{err}");
        // Unset, the field stays out of the serde form (and so out of every existing stage key).
        cfg.entry_fraction = None;
        assert!(serde_json::to_value(&cfg).unwrap().get("entry_fraction").is_none());
    }

    #[test]
    fn undefined_curve_values_survive_a_checkpoint_round_trip() {
        let row = CurveRow {
            episode: 3,
            success: false,
            steps: 300,
            owned_steps: 0,
            transitions: 0,
            updates: 10,
            realized_utd: f64::NAN,
            critic_loss: f64::NAN,
            q_mean: 0.5,
            actor_q: f64::NAN,
            actor_deviation: f64::NAN,
            actor_smoothness: f64::NAN,
            actor_loss: f64::NAN,
            lambda_q: 0.05,
            lambda_ref: 7.0,
            val_success: None,
        };
        let text = serde_json::to_string(&row).unwrap();
        assert!(text.contains("\"realized_utd\":null"), "{text}");
        let back: CurveRow = serde_json::from_str(&text).unwrap();
        assert!(back.realized_utd.is_nan() && back.actor_loss.is_nan());
        assert_eq!(back.q_mean, 0.5);
        assert_eq!(curve_csv(&[back]).lines().nth(1).unwrap().split(',').nth(6), Some(""));
    }
}
