//! `routerlt train router`: stage 4, phase selector + stabilizer grid search.
//!
//! Reads the routing dataset (`RUN/routing`, written by `routerlt collect routing`), fits f_φ with early
//! stopping on validation AUPRC, replays the validation posteriors through the stabilizer grid and writes
//! `RUN/router/{model.safetensors, config.json, metrics.json, val_predictions.jsonl}` in one atomic folder write.
//!
//! `RUN/router` is checked before any work ([`check_out`]): it may be absent, an empty folder, a router checkpoint
//! or the note `reproduce` leaves when no router could be fitted (`unavailable.json`); anything else there, or a
//! plain file, is refused (exit code 2) and left untouched.

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_data::{Expected, OutDir, Shape};
use routerlt_learn::router::{
    FitConfig, GridConstraints, RouterTrainOptions, StabilizerGrid, WindowSpec, read_routing_dataset, train_router,
};
use serde::Serialize;
use std::path::{Path, PathBuf};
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
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_core::MAX_WINDOW as u64), default_value_t = 2)]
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
    #[arg(long, value_parser = super::bounded::<usize>(1, routerlt_learn::limits::MAX_BATCH as u64), default_value_t = 256)]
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
    /// Replace an existing router (`RUN/router`) at the output folder (anything else there is refused, with or without it).
    #[arg(long)]
    #[serde(skip)]
    pub force: bool,
}

/// What `reproduce` writes into `RUN/router` when the routing labels hold no critical-phase decision.
const UNAVAILABLE: &str = "unavailable.json";

/// Whether `train router` may write `out` (`RUN/router`): absent, an empty folder, or (with `force`) a router
/// checkpoint (config.json of kind `router` whose `config` is a [`RouterConfig`], and model.safetensors) or a
/// folder holding only `reproduce`'s `unavailable.json` (and its stage marker). Anything else is a usage error
/// naming the path and what it holds.
///
/// [`RouterConfig`]: routerlt_learn::router::RouterConfig
pub fn check_out(out: &Path, force: bool) -> anyhow::Result<OutDir> {
    let is_router_config =
        |c: &serde_json::Value| serde_json::from_value::<routerlt_learn::router::RouterConfig>(c.clone()).is_ok();
    let checkpoint =
        Shape::Checkpoint { kind: routerlt_learn::router::ROUTER_KIND, config: Some(&is_router_config) };
    let router_folder = |p: &Path| {
        routerlt_data::out_dir::holds(p, &checkpoint)
            || (p.join(UNAVAILABLE).is_file()
                && std::fs::read_dir(p).is_ok_and(|entries| {
                    entries.flatten().all(|e| e.file_name() == UNAVAILABLE || e.file_name() == ".stage.json")
                }))
    };
    let expected = Expected {
        what: "a router checkpoint (config.json of kind `router` + model.safetensors)",
        shape: Shape::Custom(&router_folder),
        flag: "--force",
    };
    match routerlt_data::check_out_dir(out, &expected, force) {
        Ok(o) => Ok(o),
        Err(e) => crate::usage_bail!("{e}"),
    }
}

/// Run the command: `--force` allows replacing an artifact of the same kind at the output; anything else that
/// exists there is refused by [`check_out`].
pub fn run(args: Args) -> anyhow::Result<()> {
    let force = args.force;
    let out = args.run.join("router");
    check_out(&out, force)?;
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
    // Context, not a new message: `reproduce` tells "nothing to learn" apart by the error's type.
    .with_context(|| dataset.display().to_string())?;
    let fit_seconds = start.elapsed().as_secs_f64();
    bar.finish_and_clear();
    // Again: something may have appeared at RUN/router while the router trained.
    check_out(&out, force)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cmd::train_vla::tests::{snapshot, usage_error};

    fn args(run: &Path) -> Args {
        Args {
            force: false,
            run: run.to_path_buf(),
            dataset: None,
            window: 2,
            stride_seconds: 0.5,
            delta_r: None,
            epochs: 1,
            batch_size: 256,
            lr: 1e-3,
            patience: 15,
            seed: 0,
            grid: None,
            recall_floor: 1.0,
            false_entry_ceiling: 0.1,
            tolerance: 2,
        }
    }

    /// A router checkpoint at `dir` (config.json of kind `router` with a valid config, weights present).
    fn router_checkpoint(dir: &Path) {
        let cfg = routerlt_learn::router::RouterConfig {
            w: 2,
            stride: 10,
            delta_r: 5,
            d_z: 3,
            hidden: 4,
            controllers: 2,
            standardization: routerlt_learn::router::Standardization { mean: vec![0.0; 3], std: vec![1.0; 3] },
            eta: routerlt_core::StabilizerParams::default(),
            critical_phases: vec!["pickup".into()],
        };
        std::fs::create_dir_all(dir).unwrap();
        let env = serde_json::json!({"kind": "router", "format_version": 1, "config": cfg});
        std::fs::write(dir.join("config.json"), env.to_string()).unwrap();
        std::fs::write(dir.join("model.safetensors"), b"weights").unwrap();
    }

    #[test]
    fn train_router_refuses_a_foreign_router_folder_and_a_file_and_leaves_them_untouched() {
        let d = tempfile::tempdir().unwrap();
        // `--run` pointed at a folder whose `router/` is not a router: a user's files, or a copied run directory.
        let run = d.path().join("run");
        std::fs::create_dir_all(run.join("router").join("vla")).unwrap();
        std::fs::write(run.join("router").join("report.json"), b"{}").unwrap();
        let before = snapshot(&run);
        for force in [false, true] {
            let e = usage_error(super::run(Args { force, ..args(&run) }));
            let want = format!(
                "{}: holds report.json, vla/, which is not a router checkpoint",
                run.join("router").display()
            );
            assert!(e.starts_with(&want), "{e}");
        }
        assert!(snapshot(&run) == before, "the folder changed");
        // RUN/router as a plain file: refused before the (missing) routing dataset is even looked for.
        let file_run = d.path().join("file-run");
        std::fs::create_dir(&file_run).unwrap();
        std::fs::write(file_run.join("router"), b"not a router").unwrap();
        let e = usage_error(super::run(args(&file_run)));
        assert!(e.contains("router: is a plain file (12 bytes), not a folder"), "{e}");
        assert_eq!(std::fs::read(file_run.join("router")).unwrap(), b"not a router");
        assert_eq!(std::fs::read_dir(&file_run).unwrap().count(), 1);
    }

    #[test]
    fn train_router_replaces_a_router_or_reproduces_note_only_with_force() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("run");
        router_checkpoint(&run.join("router"));
        let before = snapshot(&run);
        let e = usage_error(super::run(args(&run)));
        assert!(e.contains("already holds a router checkpoint") && e.contains("pass --force"), "{e}");
        assert!(snapshot(&run) == before);
        // With force the folder is accepted: the command goes on to the routing dataset (absent here).
        let e = usage_error(super::run(Args { force: true, ..args(&run) }));
        assert!(e.starts_with("no routing dataset at"), "{e}");
        assert!(snapshot(&run) == before, "nothing is replaced before a router is trained");
        // The note reproduce leaves when no router could be fitted is the router stage's own output.
        let note = d.path().join("note");
        std::fs::create_dir_all(note.join("router")).unwrap();
        std::fs::write(note.join("router").join(UNAVAILABLE), b"{}").unwrap();
        std::fs::write(note.join("router").join(".stage.json"), b"{}").unwrap();
        assert_eq!(check_out(&note.join("router"), true).unwrap(), OutDir::SameKind);
        // An empty RUN/router (what the stage runner hands `reproduce`'s router stage) is fine without force.
        let empty = d.path().join("empty");
        std::fs::create_dir_all(empty.join("router")).unwrap();
        assert_eq!(check_out(&empty.join("router"), false).unwrap(), OutDir::Empty);
    }
}
