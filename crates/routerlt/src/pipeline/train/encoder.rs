//! Stage 2, the RL-token encoder (`routerlt train encoder`, and `reproduce`'s `encoder` stages).
//!
//! Runs the frozen generalist's prefix over the demonstration frames once (cached), trains E_φ with its parallel
//! reconstruction decoder, drops the decoder and writes `OUT/{config.json, model.safetensors}` atomically, then
//! `OUT/loss.{csv,svg}` and `OUT/metrics.json` with the held-out reconstruction MSE next to the mean-token
//! predictor's.
//!
//! `--out` is checked before any work ([`check_out`]): it may be absent, an empty folder, or an encoder checkpoint
//! to replace; a run directory, the generalist's checkpoint, a dataset, a user's folder or a plain file is refused
//! (exit code 2) and left untouched.

use crate::pipeline::train::vla::plot;
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_data::OutDir;
use routerlt_learn::encoder::{EncoderConfig, EncoderTrainConfig, FrozenEncoder, prefix_cache, train_encoder};
use routerlt_learn::vla::{DemoSet, Vla};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The stage's typed configuration (what the command's flags and `reproduce` build). Its serde form, with the
/// paths and the switches that do not change the artifact skipped, is the stage's cache key.
#[derive(Debug, Serialize)]
pub struct EncoderStage {
    /// The trained generalist (RUN/vla).
    #[serde(skip)]
    pub vla: PathBuf,
    /// Demonstration dataset (LeRobotDataset v3.0 directory).
    #[serde(skip)]
    pub data: PathBuf,
    /// Output checkpoint folder (e.g. RUN/encoder).
    #[serde(skip)]
    pub out: PathBuf,
    /// The image-only ablation: the encoder does not see the language tokens.
    pub image_only: bool,
    /// d_z.
    pub d_z: usize,
    /// Optimizer steps.
    pub steps: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Learning rate.
    pub lr: f64,
    /// Seed.
    pub seed: u64,
    /// Frames whose prefix is cached for training (evenly spaced over the dataset).
    pub max_frames: usize,
    /// Held-out episodes (the last ones) for the reconstruction metric.
    pub val_episodes: usize,
    /// Gradient shards per step, one thread each (the weights depend on this count, not on the cores).
    pub grad_shards: usize,
    /// Weight of the keypoint tokens in the reconstruction loss ([`EncoderTrainConfig::keypoint_weight`]). Left out
    /// of the stage key at 1, the plain MSE, so runs from before the option keep their keys.
    #[serde(skip_serializing_if = "is_one")]
    pub keypoint_weight: f32,
    /// Replace an existing encoder checkpoint at the output folder (anything else there is refused, with or without it).
    #[serde(skip)]
    pub force: bool,
}

fn is_one(w: &f32) -> bool {
    *w == 1.0
}

/// Whether `train encoder` may write `out`: absent, an empty folder, or (with `force`) an encoder checkpoint —
/// config.json of kind `encoder` whose `config` is an [`EncoderConfig`], and model.safetensors. Anything else is a
/// usage error naming the path and what it holds.
pub fn check_out(out: &Path, force: bool) -> anyhow::Result<OutDir> {
    crate::check_checkpoint_out::<EncoderConfig>(
        out,
        force,
        routerlt_learn::encoder::KIND,
        "an encoder checkpoint (config.json of kind `encoder` + model.safetensors)",
    )
}

/// Run the command: `--force` allows replacing an artifact of the same kind at the output; anything else that
/// exists there is refused by [`check_out`].
pub fn run(args: &EncoderStage) -> anyhow::Result<()> {
    let force = args.force;
    if args.d_z == 0 || args.steps == 0 || args.batch_size == 0 {
        crate::usage_bail!("--d-z, --steps and --batch-size must be ≥ 1");
    }
    if !(args.keypoint_weight.is_finite() && args.keypoint_weight > 0.0) {
        crate::usage_bail!("--keypoint-weight {}: must be finite and > 0", args.keypoint_weight);
    }
    if args.grad_shards == 0 || args.grad_shards > args.batch_size {
        crate::usage_bail!("--grad-shards {}: must be in 1..=--batch-size ({})", args.grad_shards, args.batch_size);
    }
    check_out(&args.out, force)?;
    let device = routerlt_learn::default_device();
    let vla = Vla::load(&args.vla, &device)
        .with_context(|| format!("loading the generalist from {}", args.vla.display()))?;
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
        Err(e) => crate::usage_bail!("reading demonstrations: {e}"),
    };
    if demos.cameras.len() != vla.cfg.cameras.len() || demos.proprio_dim != vla.cfg.proprio_dim {
        crate::usage_bail!("{}: camera count / state dimension differ from the generalist's", args.data.display());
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
        keypoint_weight: args.keypoint_weight,
    };
    bar.set_message("training");
    bar.set_length(args.steps as u64);
    bar.set_position(0);
    let t0 = Instant::now();
    let trained = train_encoder(cfg, &train_cache, val_cache.as_ref(), &tc, &device, |s, l| {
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
        "keypoint_weight": args.keypoint_weight,
        "recon_by_kind": trained.recon_by_kind,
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
    let kinds: Vec<String> = trained
        .recon_by_kind
        .iter()
        .map(|k| {
            let pct = 100.0 * k.recon_mse / k.mean_token_mse.max(f32::MIN_POSITIVE);
            format!("{} {pct:.1} %", k.kind.name())
        })
        .collect();
    println!("  by token kind (of the mean token's error): {}", kinds.join(", "));
    Ok(())
}
