//! `routerlt train specialist`: stage 3, an RL specialist offline→online.
//!
//! Reads the frozen generalist from `RUN/vla` + `RUN/encoder`, runs warm-up episodes that execute the VLA
//! reference inside the specialist's phase window (the offline data), fits offline, then fine-tunes online for
//! `--episodes` episodes from a buffer mixing offline and online transitions (UTD `--utd`). Episodes run through
//! core's `Runtime` with the privileged selector (or, with `--full-trajectory`, with the specialist owning every
//! step and the task-success reward). Writes `RUN/specialist-<phase>/` (deployable actor, `model.safetensors` +
//! `config.json`), `RUN/specialist-<phase>.train/` (resumable state: networks, optimisers, replay buffers,
//! RNG, counters, swapped in atomically as one folder) and the learning curve `curve.csv` / `curve.svg`.

mod curve;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use routerlt_core::{
    ConstantSelector, ControllerId, Env, PhaseSelector, PrivilegedSelector, ResetOptions, Runtime, RuntimeConfig,
    StabilizerParams,
};
use routerlt_learn::replay::{ReplayBuffer, Transition, sample_mixed};
use routerlt_learn::specialist::learner::RngState;
use routerlt_learn::specialist::online::{Mode, PhaseTask, UpdatePlan, run_phase_episode};
use routerlt_learn::specialist::{Learner, RlSpecialist, SpecialistConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Embedded task: pick-place or cable-insertion.
    #[arg(long)]
    pub task: String,
    /// The specialist's privileged phase (pickup; insertion on cable-insertion).
    #[arg(long)]
    pub phase: String,
    /// Run directory (holds vla/ and encoder/).
    #[arg(long)]
    pub run: PathBuf,
    /// Online episodes.
    #[arg(long, default_value_t = 200)]
    pub episodes: u32,
    /// Warm-up episodes executing the VLA reference (offline data).
    #[arg(long, default_value_t = 20)]
    pub warmup_episodes: u32,
    /// Offline critic updates before online fine-tuning.
    #[arg(long, default_value_t = 2_000)]
    pub offline_updates: u32,
    /// Critic updates per owned env step online.
    #[arg(long, default_value_t = 5)]
    pub utd: u32,
    /// Fraction of each batch drawn from the offline buffer.
    #[arg(long, default_value_t = 0.5)]
    pub offline_fraction: f32,
    /// C, the specialist chunk length.
    #[arg(long, default_value_t = 10)]
    pub chunk: usize,
    /// Δ_b, the transition anchor stride.
    #[arg(long, default_value_t = 2)]
    pub anchor_stride: usize,
    /// C_VLA, actions queued per generalist proposal.
    #[arg(long, default_value_t = 10)]
    pub c_vla: usize,
    /// Δ_r, the router query interval.
    #[arg(long, default_value_t = 1)]
    pub delta_r: usize,
    /// Hidden width of the 2-layer actor and critics.
    #[arg(long, default_value_t = 256)]
    pub hidden: usize,
    /// Mini-batch size.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Checkpoint every N critic updates (checked at episode ends).
    #[arg(long, default_value_t = 1_000)]
    pub checkpoint_every: u64,
    /// Full-trajectory ablation: the RL policy owns every step, task-success reward.
    #[arg(long)]
    pub full_trajectory: bool,
    /// λ_Δ, weight of the temporal-smoothness penalty L_Δ (the paper: 25 for the cable pickup π_1, else 0).
    #[arg(long, default_value_t = 0.0)]
    pub lambda_delta: f32,
    /// Multiplies the λ_Q(n) schedule (0: the actor only imitates the reference — a diagnostic that the
    /// specialist machinery reproduces its reference at chunk length C).
    #[arg(long, default_value_t = 1.0)]
    pub lambda_q_scale: f32,
    /// σ of the actor's fixed Gaussian, normalized action units.
    #[arg(long)]
    pub action_std: Option<f32>,
    /// Budget of online critic updates (0 = unlimited): past it the remaining episodes still run and are recorded
    /// but update nothing. Gives the phase specialist and the full-trajectory ablation the same compute (the
    /// ablation owns ~15× more steps per episode, so at a fixed UTD it would get ~15× more updates).
    #[arg(long, default_value_t = 0)]
    pub max_updates: u64,
    /// Start every warm-up and online episode from the env's standardized entry state of this phase (reset option
    /// `entry_state`, e.g. `insertion`) instead of a full reset: phase-local practice for a phase the generalist
    /// rarely reaches on its own (cable insertion: 7 % of full episodes get to the fixture).
    #[arg(long)]
    pub entry_state: Option<String>,
    /// Task variants taken in turn, episode by episode (pick-place: target items, e.g. `--item "tomato
    /// sauce,butter,chocolate pudding"`); default: the env's choice per seed.
    #[arg(long, value_delimiter = ',')]
    pub item: Vec<String>,
    /// Continue from the last checkpoint in RUN/specialist-<phase>.train/.
    #[arg(long)]
    pub resume: bool,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Counters and curve persisted with every checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Progress {
    /// Warm-up episodes done.
    warmup_done: u32,
    /// Whether the offline fit is done.
    offline_done: bool,
    /// Online episodes done.
    online_done: u32,
    /// Critic updates done.
    updates: u64,
    /// The trainer's RNG.
    rng: RngState,
    /// The learning curve.
    curve: Vec<curve::CurveRow>,
    /// Wall seconds spent before this checkpoint.
    wall_s: f64,
}

const STATE: &str = "state";

fn save_checkpoint(
    train_dir: &Path,
    learner: &Learner,
    offline: &ReplayBuffer,
    online: &ReplayBuffer,
    progress: &Progress,
) -> anyhow::Result<()> {
    let tmp = train_dir.join(format!(".{STATE}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    learner.save_state(&tmp)?;
    offline.save(&tmp.join("offline.bin"))?;
    online.save(&tmp.join("online.bin"))?;
    routerlt_data::write_atomic(tmp.join("progress.json"), serde_json::to_string_pretty(progress)?.as_bytes())?;
    // Swap the folder in: a kill -9 leaves `state` or `state.old` complete, never a mix.
    let cur = train_dir.join(STATE);
    let old = train_dir.join(format!("{STATE}.old"));
    if cur.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old)?;
        }
        std::fs::rename(&cur, &old)?;
    }
    std::fs::rename(&tmp, &cur).with_context(|| format!("installing {}", cur.display()))?;
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    Ok(())
}

fn load_checkpoint(
    train_dir: &Path,
    cfg: &SpecialistConfig,
) -> anyhow::Result<(Learner, ReplayBuffer, ReplayBuffer, Progress)> {
    let mut dir = train_dir.join(STATE);
    if !dir.join("progress.json").exists() {
        dir = train_dir.join(format!("{STATE}.old"));
    }
    let pj = dir.join("progress.json");
    let bytes = std::fs::read(&pj).with_context(|| format!("--resume: no checkpoint at {}", pj.display()))?;
    let progress: Progress = serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", pj.display()))?;
    let learner = Learner::load_state(cfg.clone(), &dir)?;
    let (ds, c, da) = (cfg.state_dim(), cfg.chunk_len, cfg.action_dim);
    let offline = ReplayBuffer::load(&dir.join("offline.bin"), ds, c, da)?;
    let online = ReplayBuffer::load(&dir.join("online.bin"), ds, c, da)?;
    Ok((learner, offline, online, progress))
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    if !["pick-place", "cable-insertion"].contains(&args.task.as_str()) {
        crate::usage_bail!("--task must be pick-place or cable-insertion, got {:?}", args.task);
    }
    if args.chunk == 0 || args.anchor_stride == 0 || args.c_vla == 0 || args.delta_r == 0 || args.hidden == 0 {
        crate::usage_bail!("--chunk, --anchor-stride, --c-vla, --delta-r and --hidden must be ≥ 1");
    }
    if !(0.0..=1.0).contains(&args.offline_fraction) {
        crate::usage_bail!("--offline-fraction must be in [0, 1]");
    }
    let mut env = routerlt_sim::make_env(&args.task, &routerlt_sim::SimConfig::default())
        .with_context(|| format!("building env {}", args.task))?;
    let spec = env.spec().clone();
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
    let mut generalist =
        routerlt_learn::vla::EmbeddedGeneralist::load(&args.run.join("vla"), &args.run.join("encoder"))
            .with_context(|| format!("loading the generalist from {}/vla + encoder", args.run.display()))?;
    let gspec = routerlt_core::Generalist::spec(&generalist);
    if gspec.horizon < args.chunk.max(args.c_vla) {
        bail!("the generalist's horizon H = {} is shorter than C / C_VLA", gspec.horizon);
    }
    let m = spec.critical_phases.len().max(1);
    let rt_cfg = RuntimeConfig {
        delta_r: args.delta_r,
        c_vla: args.c_vla,
        c_spec: args.chunk,
        window: 1,
        stride: args.delta_r,
        latent_dim: gspec.latent_dim,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: m,
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        hold_action: None,
    };
    let mut rt = Runtime::new(rt_cfg).map_err(|e| anyhow::anyhow!("runtime config: {}", e.0))?;
    let mut selector: Box<dyn PhaseSelector> = if args.full_trajectory {
        Box::new(ConstantSelector { num_controllers: m + 1, controller })
    } else {
        Box::new(PrivilegedSelector::from_spec(&spec))
    };
    let mut cfg = SpecialistConfig::new(
        gspec.latent_dim,
        spec.proprio_dim,
        args.chunk,
        spec.action_low.clone(),
        spec.action_high.clone(),
    );
    cfg.actor_hidden = vec![args.hidden; 2];
    cfg.critic_hidden = vec![args.hidden; 2];
    cfg.batch_size = args.batch;
    cfg.seed = args.seed;
    cfg.lambda_delta = args.lambda_delta;
    cfg.lambda_q = cfg.lambda_q.scaled(args.lambda_q_scale);
    if let Some(s) = args.action_std {
        cfg.action_std = s;
    }
    cfg.validate()?;

    let name = if args.full_trajectory { "full-trajectory".to_string() } else { args.phase.clone() };
    let out_dir = args.run.join(format!("specialist-{name}"));
    let train_dir = args.run.join(format!("specialist-{name}.train"));
    std::fs::create_dir_all(&train_dir).with_context(|| format!("creating {}", train_dir.display()))?;
    let cap = 200_000;
    let (mut learner, mut offline, mut online, mut progress) = if args.resume {
        load_checkpoint(&train_dir, &cfg)?
    } else {
        let rng = ChaCha8Rng::seed_from_u64(args.seed ^ 0x0123_4567_89ab_cdef);
        (
            Learner::new(cfg.clone())?,
            ReplayBuffer::new(cfg.state_dim(), cfg.chunk_len, cfg.action_dim, cap),
            ReplayBuffer::new(cfg.state_dim(), cfg.chunk_len, cfg.action_dim, cap),
            Progress {
                warmup_done: 0,
                offline_done: false,
                online_done: 0,
                updates: 0,
                rng: RngState::of(&rng),
                curve: vec![],
                wall_s: 0.0,
            },
        )
    };
    let mut rng = progress.rng.restore();
    let task = PhaseTask {
        controller,
        phase,
        full_trajectory: args.full_trajectory,
        reset: ResetOptions { entry_state: args.entry_state.clone(), ..ResetOptions::default() },
    };
    let started = std::time::Instant::now();
    let wall0 = progress.wall_s;
    let total = u64::from(args.warmup_episodes + args.episodes);
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} episodes  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(u64::from(progress.warmup_done + progress.online_done));
    let mut last_ckpt = progress.updates;
    let mut sink: Vec<Transition> = Vec::new();
    let ckpt = |learner: &Learner, off: &ReplayBuffer, on: &ReplayBuffer, p: &mut Progress, rng: &ChaCha8Rng| {
        p.rng = RngState::of(rng);
        p.wall_s = wall0 + started.elapsed().as_secs_f64();
        save_checkpoint(&train_dir, learner, off, on, p)
    };
    // Training episodes use seeds disjoint from evaluation's held-out seeds (those start at 1_000_000).
    let seed_of = |i: u32| args.seed.wrapping_mul(100_003).wrapping_add(u64::from(i));
    let episode_task =
        |i: u32| PhaseTask { reset: task.reset.for_episode(&args.item, u64::from(i)), ..task.clone() };
    // Warm-up does no updates, so it samples from nothing; its transitions are collected into `offline` after.
    let none = UpdatePlan { utd: 0, offline_fraction: args.offline_fraction, min_online: 1 };
    let no_offline = ReplayBuffer::new(cfg.state_dim(), cfg.chunk_len, cfg.action_dim, 1);
    while progress.warmup_done < args.warmup_episodes {
        let out = run_phase_episode(
            env.as_mut() as &mut dyn Env,
            &mut rt,
            &mut generalist,
            selector.as_mut(),
            &mut learner,
            &episode_task(progress.warmup_done),
            Mode::Reference,
            args.anchor_stride,
            seed_of(progress.warmup_done),
            &mut rng,
            &no_offline,
            &mut online,
            none,
            true,
            &mut sink,
        )?;
        for t in sink.drain(..) {
            offline.push(t)?;
        }
        progress.warmup_done += 1;
        bar.inc(1);
        bar.set_message(format!("warm-up: VLA reference phase success {}", u8::from(out.success)));
    }
    if !progress.offline_done {
        if !offline.is_empty() {
            let empty = ReplayBuffer::new(cfg.state_dim(), cfg.chunk_len, cfg.action_dim, 1);
            for _ in 0..args.offline_updates {
                let b = sample_mixed(
                    &offline,
                    &empty,
                    1.0,
                    cfg.batch_size,
                    &mut rng,
                    cfg.gamma,
                    &cfg.action_low,
                    &cfg.action_high,
                );
                learner.update(&b);
                progress.updates += 1;
            }
        }
        progress.offline_done = true;
        ckpt(&learner, &offline, &online, &mut progress, &rng)?;
        last_ckpt = progress.updates;
    }
    let online_start = progress.updates.min(u64::from(args.offline_updates));
    while progress.online_done < args.episodes {
        let spent = progress.updates.saturating_sub(online_start);
        let utd = if args.max_updates > 0 && spent >= args.max_updates { 0 } else { args.utd };
        let plan = UpdatePlan { utd, offline_fraction: args.offline_fraction, min_online: 1 };
        let out = run_phase_episode(
            env.as_mut() as &mut dyn Env,
            &mut rt,
            &mut generalist,
            selector.as_mut(),
            &mut learner,
            &episode_task(args.warmup_episodes + progress.online_done),
            Mode::Explore,
            args.anchor_stride,
            seed_of(args.warmup_episodes + progress.online_done),
            &mut rng,
            &offline,
            &mut online,
            plan,
            false,
            &mut sink,
        )?;
        sink.clear();
        progress.updates += out.updates;
        progress.curve.push(curve::CurveRow {
            episode: progress.online_done,
            success: out.success,
            steps: out.steps,
            owned_steps: out.owned_steps,
            updates: progress.updates,
        });
        progress.online_done += 1;
        let recent = progress.curve.iter().rev().take(20).filter(|r| r.success).count();
        bar.inc(1);
        bar.set_message(format!(
            "success {recent}/{} (last 20), {} updates",
            progress.curve.len().min(20),
            progress.updates
        ));
        if progress.updates - last_ckpt >= args.checkpoint_every {
            ckpt(&learner, &offline, &online, &mut progress, &rng)?;
            RlSpecialist::new(cfg.clone(), learner.actor_snapshot()).save(&out_dir)?;
            curve::write(&train_dir.join("curve"), &format!("{} {name} specialist", args.task), &progress.curve)?;
            last_ckpt = progress.updates;
        }
    }
    ckpt(&learner, &offline, &online, &mut progress, &rng)?;
    RlSpecialist::new(cfg.clone(), learner.actor_snapshot()).save(&out_dir)?;
    curve::write(&train_dir.join("curve"), &format!("{} {name} specialist", args.task), &progress.curve)?;
    bar.finish_and_clear();
    let succ = progress.curve.iter().filter(|r| r.success).count();
    println!(
        "specialist-{name}: {} online episodes ({succ} successes), {} updates, {:.0} s; wrote {} and {}",
        progress.curve.len(),
        progress.updates,
        progress.wall_s,
        out_dir.display(),
        train_dir.join("curve.csv").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> SpecialistConfig {
        let mut cfg = SpecialistConfig::new(2, 1, 2, vec![-1.0], vec![1.0]);
        cfg.actor_hidden = vec![8];
        cfg.critic_hidden = vec![8];
        cfg
    }

    #[test]
    fn checkpoint_round_trip_and_interrupted_swap_falls_back_to_the_old_folder() {
        let cfg = tiny();
        let dir = tempfile::tempdir().unwrap();
        let learner = Learner::new(cfg.clone()).unwrap();
        let mut online = ReplayBuffer::new(3, 2, 1, 8);
        online
            .push(Transition {
                t: 3,
                state: vec![0.0, 1.0, 2.0],
                reference: vec![0.1, 0.2],
                actions: vec![0.5],
                controllers: vec![ControllerId(1)],
                rewards: vec![1.0],
                done: true,
                next_state: vec![1.0, 1.0, 1.0],
                next_reference: vec![0.0, 0.0],
                source: routerlt_learn::replay::Source::Online,
            })
            .unwrap();
        let offline = ReplayBuffer::new(3, 2, 1, 8);
        let rng = ChaCha8Rng::seed_from_u64(5);
        let progress = Progress {
            warmup_done: 2,
            offline_done: true,
            online_done: 7,
            updates: 40,
            rng: RngState::of(&rng),
            curve: vec![],
            wall_s: 1.5,
        };
        save_checkpoint(dir.path(), &learner, &offline, &online, &progress).unwrap();
        let (_, off, on, p) = load_checkpoint(dir.path(), &cfg).unwrap();
        assert_eq!((p.online_done, p.updates, p.rng), (7, 40, progress.rng));
        assert_eq!(on, online);
        assert_eq!(off, offline);
        // A kill between the two renames leaves only `state.old`: resume must use it.
        std::fs::rename(dir.path().join(STATE), dir.path().join("state.old")).unwrap();
        let (_, _, on, _) = load_checkpoint(dir.path(), &cfg).unwrap();
        assert_eq!(on, online);
        // A different config is refused, naming the file.
        let mut other = cfg;
        other.gamma = 0.5;
        let e = load_checkpoint(dir.path(), &other).err().unwrap().to_string();
        assert!(e.contains("learner.json"), "{e}");
    }
}
