//! `routerlt train vla`: stage 1, the generalist by behaviour cloning.
//!
//! Reads a LeRobotDataset v3.0 directory of demonstrations, builds the word tokenizer from its tasks, fits the
//! normalization statistics, trains the SmolVLA-shaped generalist and writes `OUT/{config.json,
//! model.safetensors, tokenizer.json}` atomically, then `OUT/loss.{csv,svg}` and `OUT/train_report.json`
//! (samples/s, wall time, final losses).

pub mod plot;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_learn::tokenizer::Tokenizer;
use routerlt_learn::vla::{ActionHead, DemoSet, Profile, VlaTrainConfig, config_for, profile_sizes, train_vla};
use std::path::PathBuf;
use std::time::Instant;

/// Action head choice on the command line.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    /// Direct regression of the chunk.
    Regression,
    /// Flow matching, 10 Euler steps (SmolVLA).
    Flow,
}

/// Size preset on the command line.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProfileArg {
    /// Seconds; for tests.
    Tiny,
    /// The benchmark generalist.
    Default,
}

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Demonstration dataset (LeRobotDataset v3.0 directory).
    #[arg(long)]
    pub data: PathBuf,
    /// Output checkpoint folder (e.g. RUN/vla).
    #[arg(long)]
    pub out: PathBuf,
    /// Model size preset.
    #[arg(long, value_enum, default_value_t = ProfileArg::Default)]
    pub profile: ProfileArg,
    /// Action head.
    #[arg(long, value_enum, default_value_t = Head::Regression)]
    pub head: Head,
    /// H, the proposal horizon.
    #[arg(long, default_value_t = 50)]
    pub horizon: usize,
    /// Optimizer steps (default: 3000 for the default profile, 60 for tiny).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Mini-batch size.
    #[arg(long, default_value_t = 32)]
    pub batch_size: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Held-out episodes (the last ones of the dataset) for the validation loss.
    #[arg(long, default_value_t = 0)]
    pub val_episodes: usize,
    /// Use only the first N episodes of the dataset.
    #[arg(long)]
    pub max_episodes: Option<usize>,
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.batch_size == 0 || args.horizon == 0 || args.lr.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        crate::usage_bail!("--batch-size and --horizon must be ≥ 1 and --lr > 0");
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
    if steps == 0 {
        crate::usage_bail!("--steps must be ≥ 1");
    }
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
    let cfg = config_for(&demos, &tokenizer, profile, head, args.horizon);
    let tc = VlaTrainConfig { steps, batch_size: args.batch_size, lr: args.lr, seed: args.seed };
    let load_s = t0.elapsed().as_secs_f64();
    bar.set_message("training");
    bar.set_length(steps as u64);
    bar.set_position(0);
    let t1 = Instant::now();
    let trained = train_vla(cfg, tokenizer, &demos, val.as_ref(), &tc, |s, l| {
        bar.set_position(s as u64);
        if s % 10 == 0 {
            bar.set_message(format!("loss {l:.4}"));
        }
    })
    .map_err(|e| anyhow::anyhow!("training the generalist: {e}"))?;
    let train_s = t1.elapsed().as_secs_f64();
    bar.finish_and_clear();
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
