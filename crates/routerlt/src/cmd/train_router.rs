//! `routerlt train router`: stage 4, phase selector + stabilizer grid search.
//!
//! Reads the routing dataset (`RUN/routing`, written by `routerlt collect routing`), fits f_φ with early
//! stopping on validation AUPRC, replays the validation posteriors through the stabilizer grid and writes
//! `RUN/router/{model.safetensors, config.json, metrics.json, val_predictions.jsonl}` in one atomic folder write.

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_learn::router::{
    FitConfig, GridConstraints, RouterTrainOptions, StabilizerGrid, WindowSpec, read_routing_dataset, train_router,
};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of this command.
#[derive(clap::Args, Debug, Serialize)]
pub struct Args {
    /// Run directory (reads RUN/routing, writes RUN/router).
    #[arg(long)]
    #[serde(skip)]
    pub run: PathBuf,
    /// Routing dataset directory (default RUN/routing).
    #[arg(long)]
    #[serde(skip)]
    pub dataset: Option<PathBuf>,
    /// W: latents per window.
    #[arg(long, default_value_t = 2)]
    pub window: usize,
    /// Δ: window stride in seconds (converted with the dataset's control rate; must be a multiple of Δ_r).
    #[arg(long, default_value_t = 0.5)]
    pub stride_seconds: f64,
    /// Δ_r: router query interval in control steps (default: the interval the dataset was collected with).
    #[arg(long)]
    pub delta_r: Option<usize>,
    /// Maximum epochs.
    #[arg(long, default_value_t = 100)]
    pub epochs: usize,
    /// Minibatch size.
    #[arg(long, default_value_t = 256)]
    pub batch_size: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Early-stopping patience in epochs.
    #[arg(long, default_value_t = 15)]
    pub patience: usize,
    /// Seed of initialization and minibatch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stabilizer grid as JSON (`{"tau_enter": [...], "tau_exit": [...], "d_enter": [...], "d_exit": [...],
    /// "d_occ": [...]}`); default: the built-in grid.
    #[arg(long)]
    #[serde(skip)]
    pub grid: Option<PathBuf>,
    /// Floor on validation entry recall.
    #[arg(long, default_value_t = 1.0)]
    pub recall_floor: f64,
    /// Ceiling on validation false entries per episode.
    #[arg(long, default_value_t = 0.1)]
    pub false_entry_ceiling: f64,
    /// Near-boundary tolerance k (steps) of the routing constraints.
    #[arg(long, default_value_t = 2)]
    pub tolerance: usize,
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let dataset = args.dataset.clone().unwrap_or_else(|| args.run.join("routing"));
    if !dataset.join("meta.json").exists() {
        crate::usage_bail!(
            "no routing dataset at {} (run `routerlt collect routing --run {}` first)",
            dataset.display(),
            args.run.display()
        );
    }
    let (meta, rows) = read_routing_dataset(&dataset).map_err(|e| anyhow::anyhow!(e))?;
    let delta_r = args.delta_r.unwrap_or(meta.delta_r);
    if !(args.stride_seconds.is_finite() && args.stride_seconds > 0.0) {
        crate::usage_bail!("--stride-seconds must be positive, got {}", args.stride_seconds);
    }
    let stride = (args.stride_seconds * f64::from(meta.control_hz)).round() as usize;
    let window = WindowSpec { w: args.window, stride, delta_r };
    if let Err(e) = window.validate() {
        crate::usage_bail!(
            "--window {} --stride-seconds {} (= {stride} steps at {} Hz) --delta-r {delta_r}: {e}",
            args.window,
            args.stride_seconds,
            meta.control_hz
        );
    }
    let grid = match &args.grid {
        None => StabilizerGrid::default(),
        Some(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            match serde_json::from_slice(&bytes) {
                Ok(g) => g,
                Err(e) => crate::usage_bail!("{}: not a stabilizer grid: {e}", p.display()),
            }
        }
    };
    let opts = RouterTrainOptions {
        window,
        fit: FitConfig {
            hidden: 64,
            epochs: args.epochs,
            batch_size: args.batch_size,
            lr: args.lr,
            patience: args.patience,
            seed: args.seed,
        },
        grid,
        constraints: GridConstraints {
            entry_recall_floor: args.recall_floor,
            false_entries_ceiling: args.false_entry_ceiling,
            tolerance: args.tolerance,
        },
        critical_phases: meta.critical_phases.clone(),
    };
    eprintln!(
        "routing dataset {}: {} steps, {} train / {} val episodes, d_z = {}, |C| = {}; W = {}, stride = {} steps, delta_r = {}",
        dataset.display(),
        rows.len(),
        meta.train_episodes,
        meta.val_episodes,
        meta.d_z,
        meta.controllers,
        window.w,
        window.stride,
        window.delta_r
    );
    let bar = ProgressBar::new(args.epochs as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} epochs {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix("router");
    let start = Instant::now();
    let trained = train_router(&rows, meta.d_z, meta.controllers, &opts, &mut |e| {
        bar.set_position(e.epoch as u64);
        bar.set_message(format!("loss {:.4} val AUPRC {:.4}", e.train_loss, e.val_auprc));
    })
    .map_err(|e| anyhow::anyhow!("{}: {e}", dataset.display()))?;
    let fit_seconds = start.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let out = args.run.join("router");
    trained.save(&out).map_err(|e| anyhow::anyhow!(e))?;
    let g = &trained.grid;
    println!(
        "router: val AUPRC {:.4} at epoch {} of {}{}",
        trained.fit.best_val_auprc,
        trained.fit.best_epoch,
        trained.fit.epochs.len(),
        if trained.fit.stopped_early { " (early stop)" } else { "" }
    );
    let eta = g.chosen.eta;
    println!(
        "eta*: tau_enter {} tau_exit {} d_enter {} d_exit {} d_occ {} | J_val {:.4} entry recall {:.3} false entries/ep {:.3} switches/ep {:.2}",
        eta.tau_enter,
        eta.tau_exit,
        eta.d_enter,
        eta.d_exit,
        eta.d_occ,
        g.chosen.j_val,
        g.chosen.entry_recall,
        g.chosen.false_entries_per_episode,
        g.chosen.switches_per_episode
    );
    if !g.feasible {
        println!(
            "WARNING: no eta in the grid ({} candidates) meets entry recall >= {} and false entries/episode <= {}; \
             relaxed: {} (best relaxed choice reported)",
            g.rows.len(),
            g.constraints.entry_recall_floor,
            g.constraints.false_entries_ceiling,
            g.relaxation.as_deref().unwrap_or("?")
        );
    }
    println!("fit + grid search: {fit_seconds:.2} s; wrote {}", out.display());
    Ok(())
}
