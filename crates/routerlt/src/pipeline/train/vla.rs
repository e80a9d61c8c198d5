//! Stage 1, the generalist by behaviour cloning (`routerlt train vla`, and `reproduce`'s `vla` stage).
//!
//! Reads a LeRobotDataset v3.0 directory of demonstrations, builds the word tokenizer from its tasks, fits the
//! normalization statistics, trains the SmolVLA-shaped generalist and writes `OUT/{config.json,
//! model.safetensors, tokenizer.json}` atomically, then `OUT/loss.{csv,svg}` and `OUT/train_report.json`
//! (samples/s, wall time, final losses). With `--dagger-rounds R` the trained generalist is then rolled out on the
//! embedded `--task`, the scripted expert labels what it visits, and it is fine-tuned on the aggregate, R times
//! (see [`dagger`]).
//!
//! `--out` is checked before any work ([`check_out`]): it may be absent, an empty folder, or a VLA checkpoint to
//! replace; a run directory, another kind of artifact, a user's folder or a plain file is refused (exit code 2) and
//! left untouched.

pub mod dagger;
pub mod plot;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_data::OutDir;
use routerlt_learn::tokenizer::Tokenizer;
use routerlt_learn::vla::{
    ActionHead, DemoSet, LossPoint, Profile, StemActivation, VlaTrainConfig, config_for, profile_sizes, train_vla,
    train_vla_from,
};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The generalist's action head (`--head`).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Head {
    /// Direct regression of the chunk.
    Regression,
    /// Flow matching, 10 Euler steps (SmolVLA).
    Flow,
}

/// Activation of the keypoint stem's hidden layer (`--keypoint-activation`).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum KeypointActivationArg {
    /// GELU (the demo profile's stem, and what a config without the field loads as).
    Gelu,
    /// ReLU.
    Relu,
}

/// The generalist's size preset (`--profile`).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum ProfileArg {
    /// Seconds; for tests.
    Tiny,
    /// The benchmark generalist.
    Default,
}

/// The stage's typed configuration (what the command's flags and `reproduce` build). Its serde form, with the
/// paths and the switches that do not change the artifact skipped, is the stage's cache key.
#[derive(Debug, Serialize)]
pub struct VlaStage {
    /// Demonstration dataset (LeRobotDataset v3.0 directory).
    #[serde(skip)]
    pub data: PathBuf,
    /// Output checkpoint folder (e.g. RUN/vla).
    #[serde(skip)]
    pub out: PathBuf,
    /// Model size preset.
    pub profile: ProfileArg,
    /// Action head.
    pub head: Head,
    /// H, the proposal horizon.
    pub horizon: usize,
    /// Consecutive actions decoded from one action-expert token (must divide --horizon; 1 = one query per action).
    pub actions_per_query: usize,
    /// Hidden width of the per-pixel keypoint stem (32: the demo profile's GELU stem).
    pub keypoint_hidden: usize,
    /// Activation of the keypoint stem's hidden layer.
    pub keypoint_activation: KeypointActivationArg,
    /// Optimizer steps (default: 3000 for the default profile, 60 for tiny).
    pub steps: Option<usize>,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Gradient shards per step, one thread each (the weights depend on this count, not on the cores).
    pub grad_shards: usize,
    /// Seed.
    pub seed: u64,
    /// Held-out episodes (the last ones of the dataset) for the validation loss.
    pub val_episodes: usize,
    /// Use only the first N episodes of the dataset.
    pub max_episodes: Option<usize>,
    /// DAgger rounds after behaviour cloning (0: plain BC). Needs `--task`.
    pub dagger_rounds: usize,
    /// Generalist rollouts labelled by the expert per DAgger round.
    pub dagger_episodes: usize,
    /// Fine-tuning steps per DAgger round (default: `--steps`).
    pub dagger_steps: Option<usize>,
    /// Embedded task of the DAgger rollouts (pick-place | cable-insertion).
    pub task: Option<routerlt_sim::Task>,
    /// Actions of each proposal the DAgger rollouts execute (C_VLA).
    pub c_vla: usize,
    /// Replace an existing VLA checkpoint at the output folder (anything else there is refused, with or without it).
    #[serde(skip)]
    pub force: bool,
    /// Train on actions outside the env's action bounds (warned about) instead of refusing the dataset.
    #[serde(skip)]
    pub allow_out_of_range: bool,
}

/// Largest |action component| accepted from a dataset whose env is not known: anything beyond is a corrupted
/// value (a 1e30 would make the action std 1e28 and silently flatten every other action to 0 after normalizing).
pub const MAX_ABS_ACTION: f32 = 1e4;

/// Refuse demonstrations whose actions leave the bounds of the env they were recorded in (`info.json`'s
/// `robot_type` when it names an embedded env or their embodiment, else `task`), or exceed [`MAX_ABS_ACTION`] when no env is known;
/// with `allow` the count is warned about and training goes on. States and actions are finite already
/// ([`DemoSet::push`]).
pub fn check_action_range(demos: &DemoSet, data: &Path, task: Option<&str>, allow: bool) -> anyhow::Result<()> {
    let robot = routerlt_data::lerobot::Info::load(data).ok().and_then(|i| i.robot_type);
    let sim = routerlt_sim::SimConfig { image_size: 8, ..Default::default() };
    let env = [robot.as_deref(), task].into_iter().flatten().find_map(|name| {
        // Our datasets name the embodiment, whose tasks all have one action space: check against the first's.
        let env_name = if name == routerlt_sim::EMBODIMENT { routerlt_sim::EMBODIMENT_TASKS[0] } else { name };
        routerlt_sim::make_env(env_name, &sim)
            .ok()
            .map(|e| (name.to_string(), routerlt_core::Env::spec(e.as_ref()).clone()))
    });
    let d = demos.action_dim;
    let (low, high, what) = match &env {
        Some((name, spec)) if spec.action_dim == d => {
            (spec.action_low.clone(), spec.action_high.clone(), format!("the action bounds of {name}"))
        }
        Some((name, spec)) => crate::usage_bail!(
            "{}: actions have {d} components, the env {name} takes {}",
            data.display(),
            spec.action_dim
        ),
        None => (vec![-MAX_ABS_ACTION; d], vec![MAX_ABS_ACTION; d], format!("±{MAX_ABS_ACTION} (no env known)")),
    };
    // Recorded actions are the env's clipped commands; allow float slack of the recording, not real excursions.
    let slack = |i: usize| 1e-4 * (high[i] - low[i]).abs().max(1.0);
    let mut first = None;
    let mut count = 0usize;
    for (e, ep) in demos.episodes.iter().enumerate() {
        for (t, f) in ep.frames.iter().enumerate() {
            for (i, &v) in f.action.iter().enumerate() {
                if v < low[i] - slack(i) || v > high[i] + slack(i) {
                    count += 1;
                    first.get_or_insert((e, t, i, v));
                }
            }
        }
    }
    let Some((e, t, i, v)) = first else { return Ok(()) };
    let msg = format!(
        "{}: {count} action component(s) outside {what}; the first: episode {e} frame {t} component {i} = {v} \
         (bounds [{}, {}])",
        data.display(),
        low[i],
        high[i]
    );
    if !allow {
        crate::usage_bail!("{msg}; pass --allow-out-of-range to train on them anyway");
    }
    eprintln!("warning: {msg}; training on them (--allow-out-of-range)");
    Ok(())
}

/// Whether `train vla` may write `out`: absent, an empty folder, or (with `force`) a VLA checkpoint — config.json
/// of kind `vla` whose `config` is a [`VlaConfig`], and model.safetensors. Anything else is a usage error naming
/// the path and what it holds.
pub fn check_out(out: &Path, force: bool) -> anyhow::Result<OutDir> {
    crate::check_checkpoint_out::<routerlt_learn::vla::VlaConfig>(
        out,
        force,
        routerlt_learn::vla::KIND,
        "a VLA checkpoint (config.json of kind `vla` + model.safetensors)",
    )
}

/// Run the command: `--force` allows replacing an artifact of the same kind at the output; anything else that
/// exists there is refused by [`check_out`].
pub fn run(args: &VlaStage) -> anyhow::Result<()> {
    let force = args.force;
    if args.grad_shards == 0 || args.grad_shards > args.batch_size {
        crate::usage_bail!("--grad-shards {}: must be in 1..=--batch-size ({})", args.grad_shards, args.batch_size);
    }
    if args.batch_size == 0 || args.horizon == 0 || args.lr.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        crate::usage_bail!("--batch-size and --horizon must be ≥ 1 and --lr > 0");
    }
    if args.keypoint_hidden == 0 {
        crate::usage_bail!("--keypoint-hidden must be ≥ 1");
    }
    if args.actions_per_query == 0 || !args.horizon.is_multiple_of(args.actions_per_query) {
        crate::usage_bail!(
            "--actions-per-query {}: must be ≥ 1 and divide --horizon {}",
            args.actions_per_query,
            args.horizon
        );
    }
    let profile = match args.profile {
        ProfileArg::Tiny => Profile::Tiny,
        ProfileArg::Default => Profile::Default,
    };
    let head = match args.head {
        Head::Regression => ActionHead::Regression,
        Head::Flow => ActionHead::Flow { steps: 10 },
    };
    let steps = args.steps.unwrap_or(if profile == Profile::Tiny { 60 } else { 3000 });
    let dagger_steps = args.dagger_steps.unwrap_or(steps);
    if steps == 0 || dagger_steps == 0 {
        crate::usage_bail!("--steps and --dagger-steps must be ≥ 1");
    }
    let dagger = match (args.dagger_rounds, &args.task) {
        (0, _) => None,
        (_, None) => crate::usage_bail!("--dagger-rounds needs --task (the embedded env the rollouts run on)"),
        (_, Some(task)) if args.dagger_episodes == 0 || args.c_vla == 0 => {
            crate::usage_bail!("--dagger-episodes and --c-vla must be ≥ 1 (task {task})")
        }
        (_, Some(task)) => Some(dagger::DaggerConfig {
            task: *task,
            episodes: args.dagger_episodes,
            max_steps: 200,
            c_vla: args.c_vla,
            image_size: 64,
            seed_base: 2_000_000_000 + args.seed * 1_000_000,
        }),
    };
    check_out(&args.out, force)?;
    let image_size = profile_sizes(profile).0;
    let t0 = Instant::now();
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("{msg:12} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("loading");
    let mut demos = match DemoSet::from_lerobot(&args.data, image_size, args.max_episodes, |k, n| {
        bar.set_length(n as u64);
        bar.set_position(k as u64);
    }) {
        Ok(d) => d,
        Err(e) => crate::usage_bail!("reading demonstrations: {e}"),
    };
    check_action_range(&demos, &args.data, args.task.map(|t| t.name()), args.allow_out_of_range)?;
    if demos.episodes.len() <= args.val_episodes {
        crate::usage_bail!(
            "{} has {} episodes, need more than --val-episodes {}",
            args.data.display(),
            demos.episodes.len(),
            args.val_episodes
        );
    }
    let val = (args.val_episodes > 0).then(|| demos.split_tail(args.val_episodes));
    let tokenizer = Tokenizer::build(demos.tasks(), None);
    let mut cfg = config_for(&demos, &tokenizer, profile, head, args.horizon);
    cfg.actions_per_query = args.actions_per_query;
    cfg.keypoint_hidden = args.keypoint_hidden;
    cfg.keypoint_activation = match args.keypoint_activation {
        KeypointActivationArg::Gelu => StemActivation::Gelu,
        KeypointActivationArg::Relu => StemActivation::Relu,
    };
    let tc = VlaTrainConfig {
        steps,
        batch_size: args.batch_size,
        lr: args.lr,
        seed: args.seed,
        grad_shards: args.grad_shards,
    };
    let load_s = t0.elapsed().as_secs_f64();
    bar.set_message("training");
    bar.set_length(steps as u64);
    bar.set_position(0);
    let device = routerlt_learn::default_device();
    let t1 = Instant::now();
    let progress = |s: usize, l: f32| {
        bar.set_position(s as u64);
        if s.is_multiple_of(10) {
            bar.set_message(format!("loss {l:.4}"));
        }
    };
    let mut trained = train_vla(cfg, tokenizer, &demos, val.as_ref(), &tc, &device, progress)
        .map_err(|e| anyhow::anyhow!("training the generalist: {e}"))?;
    let mut curve = trained.curve.clone();
    let mut rounds = Vec::new();
    let mut samples_per_s = vec![trained.samples_per_s];
    if let Some(dc) = &dagger {
        for round in 0..args.dagger_rounds {
            bar.set_message(format!("dagger {round}"));
            let stats = dagger::collect_round(&trained.vla, dc, round, &mut demos, &bar)?;
            bar.set_message(format!("tune {round}"));
            bar.set_length(dagger_steps as u64);
            bar.set_position(0);
            let tc_r = VlaTrainConfig {
                steps: dagger_steps,
                seed: args.seed.wrapping_add(1 + round as u64),
                ..tc.clone()
            };
            let v = &trained.vla;
            let next = train_vla_from(
                v.cfg.clone(),
                v.tokenizer.clone(),
                Some(&v.model),
                &demos,
                val.as_ref(),
                &tc_r,
                &device,
                progress,
            )
            .map_err(|e| anyhow::anyhow!("fine-tuning the generalist (DAgger round {round}): {e}"))?;
            let offset = curve.last().map_or(0, |p| p.step);
            curve.extend(next.curve.iter().map(|p| LossPoint { step: p.step + offset, ..*p }));
            samples_per_s.push(next.samples_per_s);
            bar.println(format!(
                "DAgger round {round}: the generalist completed {}/{} of its rollouts; {} labelled frames added ({} in all)",
                stats.successes,
                stats.episodes,
                stats.frames,
                demos.num_frames()
            ));
            rounds.push(stats);
            trained = next;
        }
    }
    trained.curve = curve;
    trained.samples_per_s = samples_per_s.iter().sum::<f64>() / samples_per_s.len() as f64;
    let steps = steps + rounds.len() * dagger_steps;
    let train_s = t1.elapsed().as_secs_f64();
    bar.finish_and_clear();
    // Again: something may have appeared at --out while the generalist trained.
    check_out(&args.out, force)?;
    trained.vla.save(&args.out).with_context(|| format!("writing {}", args.out.display()))?;

    let train_pts: Vec<(f64, f64)> = trained.curve.iter().map(|p| (p.step as f64, f64::from(p.train))).collect();
    let val_pts: Vec<(f64, f64)> =
        trained.curve.iter().filter_map(|p| p.val.map(|v| (p.step as f64, f64::from(v)))).collect();
    let mut series = vec![plot::Series { name: "train", points: train_pts }];
    if !val_pts.is_empty() {
        series.push(plot::Series { name: "val", points: val_pts });
    }
    plot::loss_curve(&args.out.join("loss"), "generalist (behaviour cloning)", &series)?;
    let last = trained.curve.last().copied();
    let report = serde_json::json!({
        "dataset": args.data,
        "episodes": demos.episodes.len(),
        "frames": demos.num_frames(),
        "val_episodes": args.val_episodes,
        "profile": format!("{profile:?}").to_lowercase(),
        "head": trained.vla.cfg.head,
        "steps": steps,
        "batch_size": args.batch_size,
        "seed": args.seed,
        "num_params": routerlt_learn::checkpoint::module_to_tensors(&trained.vla.model).num_values(),
        "samples_per_s": trained.samples_per_s,
        "train_wall_s": train_s,
        "load_wall_s": load_s,
        "final_train_loss": last.map(|p| p.train),
        "final_val_loss": last.and_then(|p| p.val),
        "dagger": dagger.as_ref().map(|d| serde_json::json!({ "config": d, "rounds": rounds })),
    });
    routerlt_data::write_atomic(
        args.out.join("train_report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )
    .with_context(|| format!("writing {}", args.out.join("train_report.json").display()))?;
    println!(
        "generalist: {} episodes / {} frames, {steps} steps in {train_s:.1} s ({:.0} samples/s), final loss {:.4}{} → {}",
        demos.episodes.len(),
        demos.num_frames(),
        trained.samples_per_s,
        last.map_or(f32::NAN, |p| p.train),
        last.and_then(|p| p.val).map(|v| format!(" (val {v:.4})")).unwrap_or_default(),
        args.out.display()
    );
    Ok(())
}
