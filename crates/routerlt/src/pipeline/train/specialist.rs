//! Stage 3, an RL specialist offline→online (`routerlt train specialist`, and `reproduce`'s specialist stages) —
//! a thin layer over [`routerlt_learn::specialist::training`], which owns the loop.
//!
//! Loads the frozen generalist from `RUN/vla` + `RUN/encoder`, builds the env, the runtime (C_VLA, C, Δ_r) and the
//! selector (privileged, or constant with `--full-trajectory`), and trains. Writes `RUN/specialist-<phase>/`
//! (the deployed actor — the best validation point — with `selection.json`), `RUN/specialist-<phase>.train/`
//! (resumable state, swapped in atomically as one folder) and the learning curve `curve.csv` / `curve.svg`.

mod curve;

use crate::pipeline::run_dir::RunDir;
use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_core::{
    ConstantSelector, ControllerId, Env, PhaseSelector, PrivilegedSelector, ResetOptions, Runtime, RuntimeConfig,
    StabilizerParams,
};
use routerlt_learn::specialist::SpecialistConfig;
use routerlt_learn::specialist::offline::{Window, demo_transitions};
use routerlt_learn::specialist::online::{ExitGate, PhaseTask};
use routerlt_learn::specialist::training::{self, Budget, CurveRow, Observer, Scene, TrainDirs, TrainerConfig};
use serde::Serialize;
use std::path::PathBuf;

/// Stage 3's typed configuration (what `routerlt train specialist` and `reproduce` run). Its serde form, with
/// the paths and the resume switches skipped, is the stage's cache key.
#[derive(Debug, Clone, Serialize)]
pub struct SpecialistStage {
    /// Embedded task: pick-place or cable-insertion.
    pub task: routerlt_sim::Task,
    /// The specialist's privileged phase (pickup; insertion on cable-insertion).
    pub phase: String,
    /// Run directory (holds vla/ and encoder/).
    #[serde(skip)]
    pub run: PathBuf,
    /// Online episodes.
    pub episodes: u32,
    /// Warm-up episodes executing the VLA reference (offline data).
    pub warmup_episodes: u32,
    /// Demonstrations (a LeRobot dataset written by `routerlt demos`) whose phase windows join the offline
    /// buffer, with z_t and the reference recomputed by the frozen generalist for every anchor.
    #[serde(skip)]
    pub offline_demos: Option<PathBuf>,
    /// At most this many demonstrations from `--offline-demos`.
    pub offline_demo_episodes: usize,
    /// Offline critic updates before online fine-tuning.
    pub offline_updates: u32,
    /// UTD: critic updates per stored owned transition, all through the online phase (RLT: 5).
    pub utd: f64,
    /// A total of online critic updates spread over the episodes instead of a ratio (the full-trajectory
    /// ablation gets the phase specialist's total: the same update budget).
    pub update_budget: Option<u64>,
    /// Online updates begin once the offline and online buffers hold this many transitions.
    pub min_buffer: usize,
    /// Online transitions the online buffer must hold before each batch takes its configured online share
    /// (1 − `offline_fraction`); until then a batch samples every stored transition uniformly, so the first few
    /// online transitions are not each drawn into half of hundreds of batches. 0 (the default): the configured
    /// share from the first online transition.
    #[serde(skip_serializing_if = "crate::pipeline::is_default")]
    pub online_mix_min: usize,
    /// T_own: warm-up and online episodes end (truncated) once the specialist has owned this many steps;
    /// validation runs to the end. `None` (the default, left out of the stage key): no limit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub owned_step_limit: Option<u32>,
    /// Validate the deterministic actor every N online updates (and after the offline fit and at the end); the
    /// deployed actor is the best point. 0: only those two.
    pub eval_every: u64,
    /// Validation episodes per point, from fixed training-validation reset seeds (0: no validation, the final
    /// actor is deployed).
    pub eval_episodes: u32,
    /// Fraction of each batch drawn from the offline buffer.
    pub offline_fraction: f32,
    /// C, the specialist chunk length (default: the task protocol's, as evaluation deploys it).
    pub chunk: Option<usize>,
    /// Δ_b, the transition anchor stride.
    pub anchor_stride: usize,
    /// C_VLA, actions queued per generalist proposal (default: the task protocol's).
    pub c_vla: Option<usize>,
    /// Δ_r, the router query interval (default: the task protocol's).
    pub delta_r: Option<usize>,
    /// Hidden width of the 2-layer actor and critics.
    pub hidden: usize,
    /// Mini-batch size.
    pub batch: usize,
    /// Checkpoint every N critic updates (checked at episode ends).
    pub checkpoint_every: u64,
    /// Full-trajectory ablation: the RL policy owns every step, task-success reward.
    pub full_trajectory: bool,
    /// λ_Δ, weight of the temporal-smoothness penalty L_Δ (the paper: 25 for the cable pickup π_1, else 0).
    pub lambda_delta: f32,
    /// Multiplies the λ_Q(n) schedule (0: the actor only imitates the reference — a diagnostic that the
    /// specialist machinery reproduces its reference at chunk length C).
    pub lambda_q_scale: f32,
    /// σ of the actor's fixed Gaussian, normalized action units.
    pub action_std: Option<f32>,
    /// p_drop, the probability that the actor's reference input is zeroed in an update (default: the
    /// specialist default, 0.5). Left out of the stage key when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ref_dropout: Option<f32>,
    /// The phase exit pays only with the item held within this many mm of its centre along its y axis
    /// ([`routerlt_learn::specialist::online::ExitGate`], from the env's privileged state). Left out of the stage
    /// key when unset (every exit pays).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exit_grasp_tolerance_mm: Option<f32>,
    /// The phase exit pays only once the generalist has carried the item through the next phase
    /// ([`routerlt_learn::specialist::online::PhaseTask::carry`]). Left out of the stage key when off.
    #[serde(default, skip_serializing_if = "crate::pipeline::is_default")]
    pub exit_carried: bool,
    /// Residual actor with |δ| ≤ B in normalized units (â = ã + δ); default: the direct actor.
    pub residual_bound: Option<f32>,
    /// Action components L_Δ penalizes, e.g. `0,1,2,3,4,5` (the arm; default: all).
    pub lambda_delta_dims: Vec<usize>,
    /// TD3+BC-style Q-scale normalization of the actor's Q term.
    pub q_normalize: bool,
    /// The actor's loss over the offline rows of each batch only (diagnostic; left out of the stage key when off).
    #[serde(default, skip_serializing_if = "crate::pipeline::is_default")]
    pub actor_offline_only: bool,
    /// Critic re-ranking of the deployed chunk among this many candidates
    /// ([`SpecialistConfig::select_candidates`]; validation scores it too). 0: off, left out of the stage key.
    #[serde(default, skip_serializing_if = "crate::pipeline::is_default")]
    pub select_candidates: usize,
    /// Per-component exploration σ ([`SpecialistConfig::action_std_dims`]); empty: `action_std` for all (and left
    /// out of the stage key).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action_std_dims: Vec<f32>,
    /// Per-component weights of the deviation penalty ([`SpecialistConfig::lambda_ref_weights`]); empty: all 1
    /// (and left out of the stage key).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lambda_ref_weights: Vec<f32>,
    /// [low, high] clip of the critic's TD target ([`SpecialistConfig::target_clip`]); empty: unclipped (and left
    /// out of the stage key).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub target_clip: Vec<f32>,
    /// Start the warm-up, online and validation episodes (all of them, or the `--entry-state-fraction` share) from
    /// the env's standardized entry state of this phase (reset option `entry_state`, e.g. `insertion`) instead of a
    /// full reset: phase-local practice for a phase the generalist rarely reaches on its own (cable insertion: 7 %
    /// of full episodes get to the fixture).
    pub entry_state: Option<String>,
    /// The share of episodes (warm-up, online and validation, spread evenly) that start from `entry_state`; the
    /// others start from a full reset and the generalist hands the phase over ([`TrainerConfig::entry_fraction`];
    /// beyond the paper). Unset: every episode, and left out of the stage key.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub entry_state_fraction: Option<f32>,
    /// Task variants taken in turn, episode by episode (pick-place: target items, e.g. `--item "tomato
    /// sauce,butter,chocolate pudding"`); default: the env's choice per seed.
    pub item: Vec<String>,
    /// The design table's upper-bound learner: q_t also holds the target's pose relative to the TCP, read from
    /// the simulator ([`crate::pipeline::privileged`]; pick-place, without `--offline-demos`, whose recorded frames
    /// hold no pose). Not a deployable specialist: only `eval --method oracle-rlt` runs it. Left out of the stage
    /// key when false, so every other run keeps its cache.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub privileged_pose: bool,
    /// Continue from the last checkpoint in RUN/specialist-<phase>.train/ (refused when a training argument
    /// differs).
    #[serde(skip)]
    pub resume: bool,
    /// Start over even though RUN/specialist-<phase>.train/ holds an earlier run's state (it is replaced).
    #[serde(skip)]
    pub force: bool,
    /// Seed.
    pub seed: u64,
}

/// The value `phase` (the env's phase `env_index`) has in the dataset at `dir`: its position in the dataset's
/// declared phase names (`routerlt demos` stores indices into one vocabulary shared by all tasks), or
/// `env_index` for a dataset that declares none. A dataset that names phases but not this one is a usage error.
pub fn dataset_phase(
    info: &routerlt_data::lerobot::Info,
    dir: &std::path::Path,
    phase: &str,
    env_index: u32,
) -> anyhow::Result<u32> {
    let Some(names) = info.phase_names() else { return Ok(env_index) };
    match names.iter().position(|n| n == phase) {
        Some(i) => Ok(i as u32),
        None => crate::usage_bail!(
            "--offline-demos {}: its privileged_phase feature has no phase {phase:?} (it names {})",
            dir.display(),
            names.join(", ")
        ),
    }
}

/// Run the command.
pub fn run(args: &SpecialistStage) -> anyhow::Result<()> {
    if !args.task.is_manipulation() {
        crate::usage_bail!("--task must be pick-place or cable-insertion, got {:?}", args.task);
    }
    if !(0.0..=1.0).contains(&args.offline_fraction) {
        crate::usage_bail!("--offline-fraction must be in [0, 1]");
    }
    if let Some(f) = args.entry_state_fraction {
        if args.entry_state.is_none() {
            crate::usage_bail!("--entry-state-fraction {f} needs --entry-state (the entry the share starts from)");
        }
        if !(0.0..=1.0).contains(&f) {
            crate::usage_bail!("--entry-state-fraction {f}: must be in [0, 1]");
        }
    }
    if let Some(mm) = args.exit_grasp_tolerance_mm
        && !(mm.is_finite() && mm >= 0.0)
    {
        crate::usage_bail!("--exit-grasp-tolerance-mm {mm}: must be a finite distance ≥ 0");
    }
    let mut env = args
        .task
        .make_env(&routerlt_sim::SimConfig::default())
        .with_context(|| format!("building env {}", args.task))?;
    let spec = env.spec().clone();
    // One protocol per task is the source of C, C_VLA and Δ_r; a flag overrides it explicitly.
    let proto = crate::pipeline::components::Protocol::for_task(args.task, spec.control_hz);
    let (c, c_vla, delta_r) = (
        args.chunk.unwrap_or(proto.c_spec),
        args.c_vla.unwrap_or(proto.c_vla),
        args.delta_r.unwrap_or(proto.delta_r),
    );
    if c == 0 || args.anchor_stride == 0 || c_vla == 0 || delta_r == 0 || args.hidden == 0 {
        crate::usage_bail!("--chunk, --anchor-stride, --c-vla, --delta-r and --hidden must be ≥ 1");
    }
    let Some(phase) = spec.phase_index(&args.phase) else {
        crate::usage_bail!("{} has no phase {:?}; phases: {}", args.task, args.phase, spec.phase_names.join(", "));
    };
    let controller = spec.controller_of_phase(phase);
    if controller.is_generalist() && !args.full_trajectory {
        crate::usage_bail!(
            "phase {:?} is not precision-critical on {} (critical: {})",
            args.phase,
            args.task,
            spec.critical_phases.join(", ")
        );
    }
    let controller = if controller.is_generalist() { ControllerId::specialist(0) } else { controller };
    if args.privileged_pose {
        if !args.task.exposes_pose() {
            crate::usage_bail!("--privileged-pose: {} exposes no target pose; pick-place does", args.task);
        }
        if let Some(dir) = &args.offline_demos {
            crate::usage_bail!(
                "--privileged-pose with --offline-demos {}: the recorded frames hold no target pose; \
                 train from the warm-up rollouts only",
                dir.display()
            );
        }
    }
    let device = routerlt_learn::default_device();
    let mut generalist = routerlt_learn::vla::EmbeddedGeneralist::load(
        &RunDir::new(&args.run).vla(),
        &RunDir::new(&args.run).encoder(),
        &device,
    )
    .with_context(|| format!("loading the generalist from {}/vla + encoder", args.run.display()))?;
    let gspec = routerlt_core::Generalist::spec(&generalist);
    if gspec.horizon < c.max(c_vla) {
        bail!("the generalist's horizon H = {} is shorter than C / C_VLA", gspec.horizon);
    }
    let m = spec.critical_phases.len().max(1);
    let rt_cfg = RuntimeConfig {
        delta_r,
        c_vla,
        c_spec: c,
        window: 1,
        stride: delta_r,
        latent_dim: gspec.latent_dim,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: m,
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        hold_action: None,
    };
    let mut rt = Runtime::new(rt_cfg).map_err(|e| anyhow::anyhow!("runtime config: {}", e.message()))?;
    let mut selector: Box<dyn PhaseSelector> = if args.full_trajectory {
        Box::new(ConstantSelector { num_controllers: m + 1, controller })
    } else {
        Box::new(PrivilegedSelector::from_spec(&spec))
    };
    let generalist_proprio = generalist.vla().cfg.proprio_dim;
    let mut pose_env;
    let env: &mut dyn Env = if args.privileged_pose {
        pose_env = crate::pipeline::privileged::PoseInProprio::new(env.as_mut(), args.task)
            .map_err(|e| anyhow::anyhow!("--privileged-pose: {e}"))?;
        &mut pose_env
    } else {
        env.as_mut()
    };
    let spec = env.spec().clone();
    let cfg = specialist_config(args, c, gspec.latent_dim, &spec)?;
    let trainer = trainer_config(args);
    trainer.validate()?;
    let name = if args.full_trajectory { "full-trajectory".to_string() } else { args.phase.clone() };
    let dirs = TrainDirs {
        out: RunDir::new(&args.run).specialist(&name),
        train: RunDir::new(&args.run).specialist_train(&name),
    };
    let offline_extra = match &args.offline_demos {
        None => Vec::new(),
        Some(dir) => {
            let ds = routerlt_data::lerobot::LeRobotDataset::open(dir)
                .with_context(|| format!("opening the offline demonstrations {}", dir.display()))?;
            let window = if args.full_trajectory {
                Window::FullTrajectory
            } else {
                Window::Phase(dataset_phase(ds.info(), dir, &args.phase, phase)?)
            };
            let t0 = std::time::Instant::now();
            let tr =
                demo_transitions(&ds, &mut generalist, window, c, args.anchor_stride, args.offline_demo_episodes)?;
            println!(
                "offline: {} transitions from the {} window of {} demonstrations ({:.1} s)",
                tr.len(),
                name,
                ds.episodes().len().min(args.offline_demo_episodes),
                t0.elapsed().as_secs_f64()
            );
            tr
        }
    };
    let task = PhaseTask {
        controller,
        phase,
        full_trajectory: args.full_trajectory,
        reset: ResetOptions { entry_state: args.entry_state.clone(), ..ResetOptions::default() },
        owned_step_limit: None,
        exit_gate: args
            .exit_grasp_tolerance_mm
            .map(|mm| ExitGate { tolerance: mm / 1000.0, offset: crate::pipeline::entries::item_frame_offset }),
        carry: args.exit_carried,
    };
    let bar = ProgressBar::new(u64::from(args.warmup_episodes + args.episodes));
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} episodes  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut observer = Shown { bar: bar.clone(), title: format!("{} {name} specialist", args.task), failed: None };
    let mut stripped;
    let scene_generalist: &mut dyn routerlt_core::Generalist = if args.privileged_pose {
        stripped = crate::pipeline::privileged::ProprioPrefix::new(&mut generalist, generalist_proprio);
        &mut stripped
    } else {
        &mut generalist
    };
    let summary = training::train(
        &trainer,
        cfg,
        &task,
        Scene { env, rt: &mut rt, generalist: scene_generalist, selector: selector.as_mut(), device: &device },
        offline_extra,
        &dirs,
        args.resume,
        args.force,
        &mut observer,
    )?;
    bar.finish_and_clear();
    if let Some(e) = observer.failed {
        eprintln!("warning: the learning-curve figure was not drawn: {e:#}");
    }
    let chosen = summary.chosen.as_ref().map_or("the final actor (no validation)".to_string(), |c| {
        format!(
            "the actor after {} online episodes / {} updates (validation {}/{})",
            c.online_episodes, c.updates, c.successes, c.episodes
        )
    });
    println!(
        "specialist-{name}: {} online episodes ({} successes), {} updates ({} online, realized UTD {:.2}), {:.0} s; \
         deployed {chosen}; wrote {} and {}",
        summary.episodes,
        summary.successes,
        summary.updates,
        summary.online_updates,
        summary.realized_utd,
        summary.wall_s,
        dirs.out.display(),
        dirs.train.join("curve.csv").display()
    );
    Ok(())
}

/// The progress bar and the curve figure.
struct Shown {
    bar: ProgressBar,
    title: String,
    failed: Option<anyhow::Error>,
}

impl Observer for Shown {
    fn episode(&mut self, phase: &str, done: u64, _total: u64, message: &str) {
        self.bar.set_position(done);
        self.bar.set_message(format!("{phase}: {message}"));
    }
    fn curve(&mut self, dirs: &TrainDirs, rows: &[CurveRow]) {
        if let Err(e) = curve::draw(&dirs.train.join("curve"), &self.title, rows) {
            self.failed = Some(e);
        }
    }
}

/// The learner's configuration from the stage's.
fn specialist_config(
    args: &SpecialistStage,
    chunk: usize,
    latent_dim: usize,
    spec: &routerlt_core::EnvSpec,
) -> anyhow::Result<SpecialistConfig> {
    let mut cfg = SpecialistConfig::new(
        latent_dim,
        spec.proprio_dim,
        chunk,
        spec.action_low.clone(),
        spec.action_high.clone(),
    );
    cfg.actor_hidden = vec![args.hidden; 2];
    cfg.critic_hidden = vec![args.hidden; 2];
    cfg.batch_size = args.batch;
    cfg.seed = args.seed;
    cfg.lambda_delta = args.lambda_delta;
    cfg.lambda_q = cfg.lambda_q.scaled(args.lambda_q_scale);
    cfg.residual_bound = args.residual_bound;
    cfg.lambda_delta_dims = (!args.lambda_delta_dims.is_empty()).then(|| args.lambda_delta_dims.clone());
    cfg.q_normalize = args.q_normalize;
    cfg.actor_offline_only = args.actor_offline_only;
    cfg.select_candidates = args.select_candidates;
    cfg.action_std_dims = (!args.action_std_dims.is_empty()).then(|| args.action_std_dims.clone());
    cfg.lambda_ref_weights = (!args.lambda_ref_weights.is_empty()).then(|| args.lambda_ref_weights.clone());
    cfg.target_clip = match args.target_clip[..] {
        [] => None,
        [lo, hi] => Some([lo, hi]),
        _ => crate::usage_bail!("--target-clip takes LOW,HIGH, got {:?}", args.target_clip),
    };
    // `spec` is the env the learner sees: with --privileged-pose its q_t already counts the pose.
    cfg.privileged_pose = args.privileged_pose;
    if let Some(s) = args.action_std {
        cfg.action_std = s;
    }
    if let Some(p) = args.ref_dropout {
        cfg.ref_dropout = p;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// The trainer's configuration from the stage's.
pub fn trainer_config(args: &SpecialistStage) -> TrainerConfig {
    TrainerConfig {
        episodes: args.episodes,
        warmup_episodes: args.warmup_episodes,
        offline_updates: args.offline_updates,
        budget: match args.update_budget {
            Some(total) => Budget::Updates { total },
            None => Budget::Utd { ratio: args.utd },
        },
        offline_fraction: args.offline_fraction,
        min_buffer: args.min_buffer,
        online_mix_min: args.online_mix_min,
        owned_step_limit: args.owned_step_limit,
        anchor_stride: args.anchor_stride,
        checkpoint_every: args.checkpoint_every,
        eval_every: args.eval_every,
        eval_episodes: args.eval_episodes,
        buffer_capacity: 200_000,
        items: args.item.clone(),
        entry_fraction: args.entry_state_fraction,
        seed: args.seed,
    }
}
