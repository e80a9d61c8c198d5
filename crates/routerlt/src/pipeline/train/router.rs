//! Stage 4, the phase selector f_φ and the stabilizer grid search (`routerlt train router`, and `reproduce`'s
//! `router` stages).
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

use crate::pipeline::run_dir::RunDir;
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

/// The stage's typed configuration (what the command's flags and `reproduce` build). Its serde form, with the
/// paths and the switches that do not change the artifact skipped, is the stage's cache key.
#[derive(Clone, Debug, Serialize)]
pub struct RouterStage {
    /// Run directory (reads RUN/routing, writes RUN/router).
    #[serde(skip)]
    pub run: PathBuf,
    /// Routing dataset directory (default RUN/routing).
    #[serde(skip)]
    pub dataset: Option<PathBuf>,
    /// W: latents per window.
    pub window: usize,
    /// Δ: window stride in seconds (converted with the dataset's control rate; must be a multiple of Δ_r).
    pub stride_seconds: f64,
    /// Δ_r: router query interval in control steps (default: the interval the dataset was collected with).
    pub delta_r: Option<usize>,
    /// Maximum epochs.
    pub epochs: usize,
    /// Minibatch size.
    pub batch_size: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Early-stopping patience in epochs.
    pub patience: usize,
    /// Seed of initialization and minibatch order.
    pub seed: u64,
    /// Stabilizer grid as JSON (`{"tau_enter": [...], "tau_exit": [...], "d_enter": [...], "d_exit": [...],
    /// "d_occ": [...]}`); default: the built-in grid.
    #[serde(skip)]
    pub grid: Option<PathBuf>,
    /// Floor on validation entry recall.
    pub recall_floor: f64,
    /// Ceiling on validation false entries per episode.
    pub false_entry_ceiling: f64,
    /// Near-boundary tolerance k (steps) of the routing constraints.
    pub tolerance: usize,
    /// Replace an existing router (`RUN/router`) at the output folder (anything else there is refused, with or without it).
    #[serde(skip)]
    pub force: bool,
    /// Relabel rounds N (0: none): refit on labels from the deployed RouteRLT's own rollouts N times and write
    /// `RUN/router-relabel` instead of `RUN/router` (at most 10).
    #[serde(skip_serializing_if = "crate::pipeline::is_default")]
    pub relabel_rounds: u32,
    /// Rollouts per relabel round (default: as many as the routing set's episodes).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub relabel_episodes: Option<usize>,
    /// Task variants the relabel rollouts take in turn (e.g. `--task "tomato sauce,butter"`; default: the routing
    /// set's, which `meta.json` records from format `/2` on).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub task: Vec<String>,
    /// Camera size of the relabel rollouts (default: the routing set's, else 64).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_size: Option<u32>,
}

/// Where `train router` writes: `RUN/router`, or `RUN/router-relabel` with relabel rounds.
pub fn out_dir(args: &RouterStage) -> PathBuf {
    args.run.join(if args.relabel_rounds > 0 { "router-relabel" } else { "router" })
}

/// What `reproduce` writes into a stage folder whose artefact could not be produced (with the reason): into
/// `RUN/router` when the routing labels hold no critical-phase decision.
pub const UNAVAILABLE: &str = "unavailable.json";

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
pub fn run(args: &RouterStage) -> anyhow::Result<()> {
    let force = args.force;
    let out = out_dir(args);
    if args.relabel_rounds > routerlt_learn::router::MAX_RELABEL_ROUNDS {
        crate::usage_bail!(
            "--relabel-rounds {}: must be at most {}",
            args.relabel_rounds,
            routerlt_learn::router::MAX_RELABEL_ROUNDS
        );
    }
    if args.relabel_rounds == 0
        && (args.relabel_episodes.is_some() || !args.task.is_empty() || args.image_size.is_some())
    {
        crate::usage_bail!(
            "--relabel-episodes, --task and --image-size configure relabel rounds: pass --relabel-rounds N"
        );
    }
    if let Some(n) = args.relabel_episodes
        && !(2..=100_000).contains(&n)
    {
        crate::usage_bail!(
            "--relabel-episodes {n}: must be in 2..=100000 (one training and one validation rollout)"
        );
    }
    check_out(&out, force)?;
    let dataset = args.dataset.clone().unwrap_or_else(|| RunDir::new(&args.run).routing());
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
    let device = routerlt_learn::default_device();
    let start = Instant::now();
    let (trained, union) = if args.relabel_rounds == 0 {
        let trained = train_router(&rows, meta.d_z, meta.controllers, &opts, &device, &mut |e| {
            bar.set_position(e.epoch as u64);
            bar.set_message(format!("loss {:.4} val AUPRC {:.4}", e.train_loss, e.val_auprc));
        })
        // Context, not a new message: `reproduce` tells "nothing to learn" apart by the error's type.
        .with_context(|| dataset.display().to_string())?;
        (trained, None)
    } else {
        let r = relabel_rounds(args, &dataset, &meta, rows, &opts, &device, &bar)?;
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
    args: &RouterStage,
    dataset: &Path,
    meta: &RoutingMeta,
    rows: Vec<RoutingRow>,
    opts: &RouterTrainOptions,
    device: &routerlt_learn::Device,
    bar: &ProgressBar,
) -> anyhow::Result<Relabelled> {
    use crate::pipeline::components::{Protocol, runtime_config, trained_bank};
    if let (Some(a), Some(m)) = (args.image_size, meta.image_size)
        && a != m
    {
        crate::usage_bail!(
            "--image-size {a}: {} records image_size {m}; the relabel rollouts must see the routing set's camera",
            dataset.join("meta.json").display()
        );
    }
    let image_size = args.image_size.or(meta.image_size).unwrap_or(64);
    let sim = routerlt_sim::SimConfig { image_size, ..Default::default() };
    let task: routerlt_sim::Task = match meta.env.parse() {
        Ok(t) => t,
        Err(e) => crate::usage_bail!("{}: env {:?}: {e}", dataset.join("meta.json").display(), meta.env),
    };
    let mut env = match task.make_env(&sim) {
        Ok(e) => e,
        Err(e) => crate::usage_bail!("{}: env {:?}: {e}", dataset.join("meta.json").display(), meta.env),
    };
    let spec = env.spec().clone();
    let (vla_dir, enc_dir) = (RunDir::new(&args.run).vla(), RunDir::new(&args.run).encoder());
    for d in [&vla_dir, &enc_dir] {
        if !d.join("config.json").exists() {
            crate::usage_bail!("{} is missing: relabel rounds deploy the run's generalist", d.display());
        }
    }
    let mut generalist = routerlt_learn::vla::EmbeddedGeneralist::load(&vla_dir, &enc_dir, device)
        .with_context(|| format!("loading the generalist from {} + {}", vla_dir.display(), enc_dir.display()))?;
    // The deployment of `eval --method routerlt`: the task's protocol, the router's η, W, Δ and Δ_r.
    let proto = Protocol::for_task(task, spec.control_hz);
    let runtime = runtime_config(&proto, &spec, meta.d_z);
    let mut owned = trained_bank(&args.run, &spec.critical_phases, proto.c_spec, device)?;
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
        device,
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
