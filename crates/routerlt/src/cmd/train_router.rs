//! `routerlt train router`: stage 4, phase selector + stabilizer grid search.
//!
//! Reads the routing dataset (`RUN/routing`, written by `routerlt collect routing`), fits f_φ with early
//! stopping on validation AUPRC, replays the validation posteriors through the stabilizer grid and writes
//! `RUN/router/{model.safetensors, config.json, metrics.json, val_predictions.jsonl}` in one atomic folder write.
//!
//! `RUN/router` is checked before any work ([`check_out`]): it may be absent, an empty folder, a router checkpoint
//! or the note `reproduce` leaves when no router could be fitted (`unavailable.json`); anything else there, or a
//! plain file, is refused (exit code 2) and left untouched.
//!
//! `--relabel-rounds N` (router labels from the deployed policy, `routerlt_learn::router::relabel`): after the
//! first fit, N times, the deployed RouteRLT — this fit's f_φ and η*, the run's generalist (`RUN/vla` +
//! `RUN/encoder`) and specialists (`RUN/specialist-<phase>`), the task's evaluation protocol (C_VLA, C) — runs on
//! fresh relabel seeds (7·10¹¹ on), every step is labelled with the privileged phase of the state it reached,
//! the rows join the routing set (`source: "relabel-R"`), f_φ is refitted on the union and η searched again. The
//! result goes to `RUN/router-relabel` (the method `routerlt-relabel`), with the union routing set in
//! `RUN/router-relabel/routing/` and every round's numbers in `metrics.json` (`rounds`); `RUN/router` is left as
//! it is.

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_data::{Expected, OutDir, Shape};
use routerlt_learn::router::{
    FitConfig, GridConstraints, RelabelOptions, Relabelled, RouterTrainOptions, RoutingMeta, RoutingRow,
    StabilizerGrid, WindowSpec, read_routing_dataset, relabel, train_router, write_routing_dataset,
};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of this command.
#[derive(clap::Args, Clone, Debug, Serialize)]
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
    /// Relabel rounds N (0: none): refit on labels from the deployed RouteRLT's own rollouts N times and write
    /// `RUN/router-relabel` instead of `RUN/router` (at most 10).
    #[arg(long, default_value_t = 0)]
    #[serde(skip_serializing_if = "is_zero")]
    pub relabel_rounds: u32,
    /// Rollouts per relabel round (default: as many as the routing set's episodes).
    #[arg(long, requires = "relabel_rounds")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relabel_episodes: Option<usize>,
    /// Task variants the relabel rollouts take in turn (e.g. `--task "tomato sauce,butter"`; default: the routing
    /// set's, which `meta.json` records from format `/2` on).
    #[arg(long, value_delimiter = ',', requires = "relabel_rounds")]
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub task: Vec<String>,
    /// Camera size of the relabel rollouts (default: the routing set's, else 64).
    #[arg(long, requires = "relabel_rounds")]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_size: Option<u32>,
}

/// serde's `skip_serializing_if` for an unused count, so adding the option left existing stage keys as they were.
fn is_zero(k: &u32) -> bool {
    *k == 0
}

/// Where `train router` writes: `RUN/router`, or `RUN/router-relabel` with relabel rounds.
pub fn out_dir(args: &Args) -> PathBuf {
    args.run.join(if args.relabel_rounds > 0 { "router-relabel" } else { "router" })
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
        Err(e) => routerlt::usage_bail!("{e}"),
    }
}

/// Run the command: `--force` allows replacing an artifact of the same kind at the output; anything else that
/// exists there is refused by [`check_out`].
pub fn run(args: Args) -> anyhow::Result<()> {
    let force = args.force;
    let out = out_dir(&args);
    if args.relabel_rounds > routerlt_learn::router::MAX_RELABEL_ROUNDS {
        routerlt::usage_bail!(
            "--relabel-rounds {}: must be at most {}",
            args.relabel_rounds,
            routerlt_learn::router::MAX_RELABEL_ROUNDS
        );
    }
    if args.relabel_rounds == 0
        && (args.relabel_episodes.is_some() || !args.task.is_empty() || args.image_size.is_some())
    {
        routerlt::usage_bail!(
            "--relabel-episodes, --task and --image-size configure relabel rounds: pass --relabel-rounds N"
        );
    }
    if let Some(n) = args.relabel_episodes
        && !(2..=100_000).contains(&n)
    {
        routerlt::usage_bail!(
            "--relabel-episodes {n}: must be in 2..=100000 (one training and one validation rollout)"
        );
    }
    check_out(&out, force)?;
    let dataset = args.dataset.clone().unwrap_or_else(|| args.run.join("routing"));
    if !dataset.join("meta.json").exists() {
        routerlt::usage_bail!(
            "no routing dataset at {} (run `routerlt collect routing --run {}` first)",
            dataset.display(),
            args.run.display()
        );
    }
    let (meta, rows) = read_routing_dataset(&dataset).map_err(|e| anyhow::anyhow!(e))?;
    let delta_r = args.delta_r.unwrap_or(meta.delta_r);
    if !(args.stride_seconds.is_finite() && args.stride_seconds > 0.0) {
        routerlt::usage_bail!("--stride-seconds must be positive, got {}", args.stride_seconds);
    }
    let stride = (args.stride_seconds * f64::from(meta.control_hz)).round() as usize;
    let window = WindowSpec { w: args.window, stride, delta_r };
    if let Err(e) = window.validate() {
        routerlt::usage_bail!(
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
                Err(e) => routerlt::usage_bail!("{}: not a stabilizer grid: {e}", p.display()),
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
    let (trained, union) = if args.relabel_rounds == 0 {
        let trained = train_router(&rows, meta.d_z, meta.controllers, &opts, &mut |e| {
            bar.set_position(e.epoch as u64);
            bar.set_message(format!("loss {:.4} val AUPRC {:.4}", e.train_loss, e.val_auprc));
        })
        // Context, not a new message: `reproduce` tells "nothing to learn" apart by the error's type.
        .with_context(|| dataset.display().to_string())?;
        (trained, None)
    } else {
        let r = relabel_rounds(&args, &dataset, &meta, rows, &opts, &bar)?;
        (r.router, Some((r.meta, r.rows)))
    };
    let fit_seconds = start.elapsed().as_secs_f64();
    bar.finish_and_clear();
    // Again: something may have appeared at RUN/router while the router trained.
    check_out(&out, force)?;
    trained.save(&out).map_err(|e| anyhow::anyhow!(e))?;
    if let Some((meta, rows)) = &union {
        // After the router: a folder holding the union without a router would not be a router folder.
        write_routing_dataset(&out.join("routing"), meta, rows).map_err(|e| anyhow::anyhow!(e))?;
        for r in &meta.rounds {
            let e = r.eta;
            println!(
                "round {}: val AUPRC {:.4} | eta ({}, {}, {}, {}, {}) | val false entries/ep {:.3} entry recall {:.3} | \
                 privileged val: false entries/ep {:.3} entry recall {:.3}",
                r.round,
                r.val_auprc,
                e.tau_enter,
                e.tau_exit,
                e.d_enter,
                e.d_exit,
                e.d_occ,
                r.val.false_entries_per_episode,
                r.val.entry_recall,
                r.privileged_val.false_entries_per_episode,
                r.privileged_val.entry_recall
            );
        }
        for r in &meta.relabel {
            let s = &r.deployed.strict;
            println!(
                "relabel round {}: {} rollouts (seeds {}…), {} successes; the deployed router: strict false entries \
                 {} ({:.3}/ep), strict entry recall {}",
                r.round,
                r.seeds.len(),
                r.seeds.first().copied().unwrap_or_default(),
                r.successes,
                s.false_entries,
                s.false_entries_per_episode,
                s.entry_recall.map_or("–".into(), |x| format!("{x:.3}"))
            );
        }
    }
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

/// The relabel rounds of `train router --relabel-rounds N` on the run's deployed components.
fn relabel_rounds(
    args: &Args,
    dataset: &Path,
    meta: &RoutingMeta,
    rows: Vec<RoutingRow>,
    opts: &RouterTrainOptions,
    bar: &ProgressBar,
) -> anyhow::Result<Relabelled> {
    use routerlt::pipeline::components::{Protocol, runtime_config, trained_bank};
    if let (Some(a), Some(m)) = (args.image_size, meta.image_size)
        && a != m
    {
        routerlt::usage_bail!(
            "--image-size {a}: {} records image_size {m}; the relabel rollouts must see the routing set's camera",
            dataset.join("meta.json").display()
        );
    }
    let image_size = args.image_size.or(meta.image_size).unwrap_or(64);
    let sim = routerlt_sim::SimConfig { image_size, ..Default::default() };
    let mut env = match routerlt_sim::make_env(&meta.env, &sim) {
        Ok(e) => e,
        Err(e) => routerlt::usage_bail!("{}: env {:?}: {e}", dataset.join("meta.json").display(), meta.env),
    };
    let spec = env.spec().clone();
    let (vla_dir, enc_dir) = (args.run.join("vla"), args.run.join("encoder"));
    for d in [&vla_dir, &enc_dir] {
        if !d.join("config.json").exists() {
            routerlt::usage_bail!("{} is missing: relabel rounds deploy the run's generalist", d.display());
        }
    }
    let mut generalist = routerlt_learn::vla::EmbeddedGeneralist::load(&vla_dir, &enc_dir)
        .with_context(|| format!("loading the generalist from {} + {}", vla_dir.display(), enc_dir.display()))?;
    // The deployment of `eval --method routerlt`: the task's protocol, the router's η, W, Δ and Δ_r.
    let proto = Protocol::for_task(&meta.env, spec.control_hz);
    let runtime = runtime_config(&proto, &spec, meta.d_z);
    let mut owned = trained_bank(&args.run, &spec.critical_phases, proto.c_spec)?;
    let mut specialists: Vec<&mut dyn routerlt_core::Specialist> =
        owned.iter_mut().map(|b| b.as_mut() as &mut dyn routerlt_core::Specialist).collect();
    let episodes = args.relabel_episodes.unwrap_or(meta.train_episodes + meta.val_episodes);
    let ropts = RelabelOptions {
        rounds: args.relabel_rounds,
        episodes,
        val_fraction: meta.val_fraction(),
        reset: routerlt_core::ResetOptions::default(),
        tasks: if args.task.is_empty() { meta.tasks.clone() } else { args.task.clone() },
    };
    eprintln!(
        "relabel: {} round(s) of {episodes} deployed-RouteRLT rollouts (C_VLA = {}, C = {}, {image_size} px)",
        ropts.rounds, proto.c_vla, proto.c_spec
    );
    let out = relabel(
        env.as_mut(),
        &runtime,
        &mut generalist,
        &mut specialists,
        meta,
        rows,
        opts,
        &ropts,
        &mut |round, e| {
            bar.set_position(e.epoch as u64);
            bar.set_message(format!("round {round}: loss {:.4} val AUPRC {:.4}", e.train_loss, e.val_auprc));
        },
        &mut |round, i, o| {
            bar.set_message(format!("relabel round {round}: rollout {}/{episodes} ({} steps)", i + 1, o.steps));
        },
    )
    // Context, not a new message: `reproduce` tells "nothing to learn" apart by the error's type.
    .with_context(|| dataset.display().to_string())?;
    let mut out = out;
    out.meta.image_size = Some(image_size);
    Ok(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::cmd::train_vla::tests::{snapshot, usage_error};

    /// `train router --run RUN --epochs 1` with every other flag at its default.
    pub(crate) fn args(run: &Path) -> Args {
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
            relabel_rounds: 0,
            relabel_episodes: None,
            task: Vec::new(),
            image_size: None,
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
    fn relabel_options_without_rounds_or_beyond_the_limit_are_refused_before_anything_is_written() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        let e = usage_error(super::run(Args { relabel_episodes: Some(4), ..args(&run) }));
        assert!(e.contains("--relabel-rounds"), "{e}");
        let e = usage_error(super::run(Args { relabel_rounds: 11, ..args(&run) }));
        assert!(e.contains("--relabel-rounds 11") && e.contains("at most 10"), "{e}");
        let e = usage_error(super::run(Args { relabel_rounds: 1, relabel_episodes: Some(1), ..args(&run) }));
        assert!(e.contains("--relabel-episodes 1"), "{e}");
        // With rounds the output is RUN/router-relabel, and RUN/router is never touched.
        let e = usage_error(super::run(Args { relabel_rounds: 1, ..args(&run) }));
        assert!(e.starts_with("no routing dataset at"), "{e}");
        assert_eq!(out_dir(&Args { relabel_rounds: 1, ..args(&run) }), run.join("router-relabel"));
        assert_eq!(std::fs::read_dir(&run).unwrap().count(), 0, "nothing was written");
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
