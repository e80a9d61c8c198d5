//! `routerlt train encoder`: stage 2, the RL-token encoder.
//!
//! Runs the frozen generalist's prefix over the demonstration frames once (cached), trains E_φ with its parallel
//! reconstruction decoder, drops the decoder and writes `OUT/{config.json, model.safetensors}` atomically, then
//! `OUT/loss.{csv,svg}` and `OUT/metrics.json` with the held-out reconstruction MSE next to the mean-token
//! predictor's.
//!
//! `--out` is checked before any work ([`check_out`]): it may be absent, an empty folder, or an encoder checkpoint
//! to replace; a run directory, the generalist's checkpoint, a dataset, a user's folder or a plain file is refused
//! (exit code 2) and left untouched.

use super::train_vla::plot;
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_data::OutDir;
use routerlt_learn::encoder::{EncoderConfig, EncoderTrainConfig, FrozenEncoder, prefix_cache, train_encoder};
use routerlt_learn::vla::{DemoSet, Vla};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of this command.
#[derive(clap::Args, Debug, Serialize)]
pub struct Args {
    /// The trained generalist (RUN/vla).
    #[arg(long)]
    #[serde(skip)]
    pub vla: PathBuf,
    /// Demonstration dataset (LeRobotDataset v3.0 directory).
    #[arg(long)]
    #[serde(skip)]
    pub data: PathBuf,
    /// Output checkpoint folder (e.g. RUN/encoder).
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    /// The image-only ablation: the encoder does not see the language tokens.
    #[arg(long)]
    pub image_only: bool,
    /// d_z.
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_learn::limits::MAX_WIDTH as u64), default_value_t = 64)]
    pub d_z: usize,
    /// Optimizer steps.
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Mini-batch size.
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_learn::limits::MAX_BATCH as u64), default_value_t = 64)]
    pub batch_size: usize,
    /// Learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frames whose prefix is cached for training (evenly spaced over the dataset).
    #[arg(long, value_parser = super::bounded::<usize>(1, 1_000_000), default_value_t = 8000)]
    pub max_frames: usize,
    /// Held-out episodes (the last ones) for the reconstruction metric.
    #[arg(long, default_value_t = 5)]
    pub val_episodes: usize,
    /// Gradient shards per step, one thread each (the weights depend on this count, not on the cores).
    #[arg(long, value_parser = super::bounded::<usize>(1, 1024), default_value_t = 1)]
    pub grad_shards: usize,
    /// Replace an existing encoder checkpoint at the output folder (anything else there is refused, with or without it).
    #[arg(long)]
    #[serde(skip)]
    pub force: bool,
}

/// Whether `train encoder` may write `out`: absent, an empty folder, or (with `force`) an encoder checkpoint —
/// config.json of kind `encoder` whose `config` is an [`EncoderConfig`], and model.safetensors. Anything else is a
/// usage error naming the path and what it holds.
pub fn check_out(out: &Path, force: bool) -> anyhow::Result<OutDir> {
    super::check_checkpoint_out::<EncoderConfig>(
        out,
        force,
        routerlt_learn::encoder::KIND,
        "an encoder checkpoint (config.json of kind `encoder` + model.safetensors)",
    )
}

/// Run the command: `--force` allows replacing an artifact of the same kind at the output; anything else that
/// exists there is refused by [`check_out`].
pub fn run(args: Args) -> anyhow::Result<()> {
    let force = args.force;
    if args.d_z == 0 || args.steps == 0 || args.batch_size == 0 {
        routerlt::usage_bail!("--d-z, --steps and --batch-size must be ≥ 1");
    }
    if args.grad_shards == 0 || args.grad_shards > args.batch_size {
        routerlt::usage_bail!(
            "--grad-shards {}: must be in 1..=--batch-size ({})",
            args.grad_shards,
            args.batch_size
        );
    }
    check_out(&args.out, force)?;
    let vla =
        Vla::load(&args.vla).with_context(|| format!("loading the generalist from {}", args.vla.display()))?;
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("{msg:12} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("loading");
    let mut demos = match DemoSet::from_lerobot(&args.data, vla.cfg.image_size, None, |k, n| {
        bar.set_length(n as u64);
        bar.set_position(k as u64);
    }) {
        Ok(d) => d,
        Err(e) => routerlt::usage_bail!("reading demonstrations: {e}"),
    };
    if demos.cameras.len() != vla.cfg.cameras.len() || demos.proprio_dim != vla.cfg.proprio_dim {
        routerlt::usage_bail!(
            "{}: camera count / state dimension differ from the generalist's",
            args.data.display()
        );
    }
    let val_n = args.val_episodes.min(demos.episodes.len().saturating_sub(1));
    let val = (val_n > 0).then(|| demos.split_tail(val_n));
    let mut cfg = EncoderConfig::for_vla(&vla, args.image_only, args.d_z);
    if !args.d_z.is_multiple_of(cfg.n_heads) {
        cfg.n_heads = 1;
    }
    bar.set_message("prefix cache");
    let train_cache = prefix_cache(&vla, &cfg, &demos, args.max_frames);
    let val_cache = val.as_ref().map(|v| prefix_cache(&vla, &cfg, v, 2000));
    let tc = EncoderTrainConfig {
        steps: args.steps,
        batch_size: args.batch_size,
        lr: args.lr,
        seed: args.seed,
        grad_shards: args.grad_shards,
    };
    bar.set_message("training");
    bar.set_length(args.steps as u64);
    bar.set_position(0);
    let t0 = Instant::now();
    let trained = train_encoder(cfg, &train_cache, val_cache.as_ref(), &tc, |s, l| {
        bar.set_position(s as u64);
        if s % 10 == 0 {
            bar.set_message(format!("mse {l:.4}"));
        }
    })
    .map_err(|e| anyhow::anyhow!("training the encoder: {e}"))?;
    let train_s = t0.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let frozen = FrozenEncoder::new(trained.cfg.clone(), trained.encoder);
    // Again: something may have appeared at --out while the encoder trained.
    check_out(&args.out, force)?;
    frozen.save(&args.out).with_context(|| format!("writing {}", args.out.display()))?;
    let pts: Vec<(f64, f64)> = trained.curve.iter().map(|&(s, l)| (s as f64, f64::from(l))).collect();
    let base = f64::from(trained.mean_token_mse);
    let base_pts = vec![(0.0, base), (args.steps as f64, base)];
    plot::loss_curve(
        &args.out.join("loss"),
        "RL-token encoder (reconstruction)",
        &[
            plot::Series { name: "train MSE", points: pts },
            plot::Series { name: "mean-token MSE", points: base_pts },
        ],
    )?;
    let metrics = serde_json::json!({
        "image_only": args.image_only,
        "d_z": args.d_z,
        "train_frames": train_cache.n,
        "eval_frames": val_cache.as_ref().map_or(train_cache.n, |c| c.n),
        "eval_split": if val_cache.is_some() { "held-out episodes" } else { "training frames" },
        "recon_mse": trained.recon_mse,
        "mean_token_mse": trained.mean_token_mse,
        "ratio": trained.recon_mse / trained.mean_token_mse.max(f32::MIN_POSITIVE),
        "train_wall_s": train_s,
    });
    routerlt_data::write_atomic(args.out.join("metrics.json"), serde_json::to_string_pretty(&metrics)?.as_bytes())
        .with_context(|| format!("writing {}", args.out.join("metrics.json").display()))?;
    println!(
        "encoder{}: reconstruction MSE {:.5} vs mean-token {:.5} ({:.1} % of it), {train_s:.1} s → {}",
        if args.image_only { " (image-only)" } else { "" },
        trained.recon_mse,
        trained.mean_token_mse,
        100.0 * trained.recon_mse / trained.mean_token_mse.max(f32::MIN_POSITIVE),
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::cmd::train_vla::tests::{copy_dir, run_dir, snapshot, usage_error};

    /// `train encoder --vla RUN/vla --data RUN/demos --out OUT --steps 2 --d-z 8` on the tiny run.
    pub(crate) fn encoder_args(run: &Path, out: &Path) -> Args {
        Args {
            force: false,
            vla: run.join("vla"),
            data: run.join("demos"),
            out: out.to_path_buf(),
            image_only: false,
            d_z: 8,
            steps: 2,
            batch_size: 8,
            lr: 1e-3,
            seed: 0,
            max_frames: 20,
            val_episodes: 0,
            grad_shards: 1,
        }
    }

    #[test]
    fn train_encoder_refuses_a_run_directory_the_generalist_and_a_file_as_out() {
        let run = run_dir();
        let before = snapshot(run);
        for force in [false, true] {
            let e = usage_error(super::run(Args { force, ..encoder_args(run, run) }));
            assert!(e.starts_with(&format!("--out {}: holds demos/, encoder/", run.display())), "{e}");
            assert!(e.contains("which is not an encoder checkpoint"), "{e}");
            // `--out RUN/vla`: the generalist the encoder reads.
            let e = usage_error(super::run(Args { force, ..encoder_args(run, &run.join("vla")) }));
            assert!(e.contains("holds a checkpoint of kind `vla`: config.json, loss.csv"), "{e}");
        }
        assert!(snapshot(run) == before, "the run directory changed");
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("encoder");
        std::fs::write(&file, b"x").unwrap();
        let e = usage_error(super::run(encoder_args(&d.path().join("no-run"), &file)));
        assert!(
            e.contains("is a plain file (1 bytes), not a folder; refusing to write an encoder checkpoint"),
            "{e}"
        );
        assert_eq!(std::fs::read(&file).unwrap(), b"x");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn train_encoder_replaces_an_encoder_checkpoint_only_with_force() {
        let run = run_dir();
        let d = tempfile::tempdir().unwrap();
        let enc = d.path().join("encoder");
        copy_dir(&run.join("encoder"), &enc);
        let before = snapshot(&enc);
        let e = usage_error(super::run(encoder_args(run, &enc)));
        assert!(e.contains("already holds an encoder checkpoint") && e.contains("pass --force"), "{e}");
        assert!(snapshot(&enc) == before);
        let mut a = encoder_args(run, &enc);
        a.seed = 5;
        super::run(Args { force: true, ..a }).unwrap();
        assert!(snapshot(&enc) != before, "the encoder was retrained");
        routerlt_learn::encoder::FrozenEncoder::load(&enc).unwrap();
    }
}
