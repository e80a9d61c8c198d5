//! Data collected under privileged routing (`routerlt collect …`, and `reproduce`'s routing and entries stages).
//!
//! `collect routing` runs the frozen generalist (`RUN/vla` + `RUN/encoder`) and the frozen specialists
//! (`RUN/specialist-<phase>`, one per critical phase, in specialist order) through core's runtime with the
//! privileged selector, and stores z_t, ȳ_t = g(y_t) and y_t per step, split into train/validation by episode,
//! in `RUN/routing`. Privileged routing is the phase label through g, except on cable-insertion where it is the
//! paper's scripted end-effector-height rule (the labels are g(y_t) either way). The collection loop itself is `routerlt_learn::router::collect_routing`, generic over core's
//! traits. `--remote-env libero:H1:P1,H2:P2|@FILE` collects from a remote env instead, one worker per endpoint
//! ([`routing_remote`]).

use crate::pipeline::run_dir::RunDir;
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_core::{
    ControllerId, Env, Generalist, PhaseSelector, PrivilegedSelector, ReferenceSpecialist, ResetOptions,
    RuleSelector, RuntimeConfig, Specialist, SpreadStats, StabilizerParams,
};
use routerlt_learn::router::{
    CollectOptions, RouterError, RoutingWorker, collect_routing_endpoints, collect_routing_with,
    write_routing_dataset,
};
use routerlt_learn::vla::EmbeddedGeneralist;
use routerlt_sim::SimConfig;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The stage's typed configuration (what the command's flags and `reproduce` build). Its serde form, with the
/// paths and the switches that do not change the artifact skipped, is the stage's cache key.
#[derive(Debug, Serialize)]
pub struct EntriesStage {
    /// Run directory (reads RUN/vla, RUN/encoder; writes RUN/entries-<phase>.json).
    #[serde(skip)]
    pub run: PathBuf,
    /// Embedded manipulation task (pick-place, cable-insertion; the connector is cable's item).
    pub task: routerlt_sim::Task,
    /// The phase whose entries are recorded.
    pub phase: String,
    /// Episodes run (those that never enter the phase add no entry).
    pub episodes: u32,
    /// Stop once this many entries are recorded (`episodes` is then the most run); `None` (left out of the stage
    /// key): run them all.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub entries: Option<u32>,
    /// Camera size of the embedded env (the evaluation's).
    pub image_size: u32,
    /// Reset option `protocol` of the recorded episodes (cable-insertion); `None`: the env's default, and left
    /// out of the stage key.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub protocol: Option<String>,
    /// Output file (default RUN/entries-<phase>.json).
    #[serde(skip)]
    pub out: Option<PathBuf>,
    /// Replace an existing entries file at the output path (anything else there is refused, with or without it).
    #[serde(skip)]
    pub force: bool,
}

/// The stage's typed configuration (what the command's flags and `reproduce` build). Its serde form, with the
/// paths and the switches that do not change the artifact skipped, is the stage's cache key.
#[derive(Debug, Serialize)]
pub struct RoutingStage {
    /// Run directory (reads RUN/vla, RUN/encoder, RUN/specialist-*; writes RUN/routing).
    #[serde(skip)]
    pub run: PathBuf,
    /// Episodes to collect (train + validation).
    pub episodes: usize,
    /// Embedded env.
    pub env: routerlt_sim::Task,
    /// Task variants taken in turn, episode by episode (e.g. pick-place objects, `--task "tomato sauce,butter"`);
    /// default: the env's own choice per seed.
    pub task: Vec<String>,
    /// Episode i is reset with seed SEED + i.
    pub seed: u64,
    /// Fraction of episodes kept for validation (a contiguous tail of seeds).
    pub val_fraction: f64,
    /// Δ_r: router query interval in control steps.
    pub delta_r: usize,
    /// C_VLA: actions executed per generalist proposal.
    pub c_vla: usize,
    /// C: specialist chunk length (and reference length).
    pub c_spec: usize,
    /// Use the generalist's own reference as every "specialist" (oracle self-route) instead of loading
    /// RUN/specialist-*: collects the same labels without trained specialists.
    pub self_route: bool,
    /// Camera size of the embedded env.
    pub image_size: u32,
    /// With `--entry-every K`: every K-th episode starts from this phase's standardized entry state (reset option
    /// `entry_state`) — for a generalist that never reaches the critical phase on its own, e.g. the tiny CI
    /// profile's, so the labels still hold decisions of its specialist.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub entry_state: Option<String>,
    /// K of `--entry-state` (episode i starts from the entry when i mod K = K − 1; 1: every episode).
    #[serde(skip_serializing_if = "crate::pipeline::is_default")]
    pub entry_every: usize,
}

/// Whether `collect entries` may write `path` (see [`crate::check_file_out`]): an entries file it wrote before.
pub fn check_entries_out(path: &Path, force: bool) -> anyhow::Result<()> {
    crate::check_file_out(path, force, "recorded entries", |b| {
        serde_json::from_slice::<crate::pipeline::entries::EntryStates>(b).is_ok()
    })
}

/// `collect entries`: record and write `RUN/entries-<phase>.json`.
pub fn entries(a: &EntriesStage) -> anyhow::Result<()> {
    if a.episodes == 0 || a.episodes > 100_000 {
        crate::usage_bail!("--episodes {}: must be in 1..=100000", a.episodes);
    }
    let path = a.out.clone().unwrap_or_else(|| a.run.join(format!("entries-{}.json", a.phase)));
    check_entries_out(&path, a.force)?;
    let e = crate::pipeline::entries::collect(
        &a.run,
        a.task,
        &a.phase,
        a.episodes,
        a.entries,
        a.image_size,
        a.protocol.as_deref(),
    )?;
    // Again just before the write: a file that appeared while the rollouts ran is not replaced either.
    check_entries_out(&path, a.force)?;
    routerlt_data::atomic::write_atomic(&path, serde_json::to_string_pretty(&e)?.as_bytes())?;
    println!(
        "{}: {} of {} {} rollouts entered {} (first seed {})",
        path.display(),
        e.offsets.len(),
        e.episodes,
        e.source,
        e.phase,
        e.first_seed
    );
    Ok(())
}

fn load_specialists(
    args: &RoutingStage,
    critical: &[String],
    device: &routerlt_learn::Device,
) -> anyhow::Result<Vec<Box<dyn Specialist>>> {
    let mut out: Vec<Box<dyn Specialist>> = Vec::new();
    for phase in critical {
        if args.self_route {
            out.push(Box::new(ReferenceSpecialist { chunk_len: args.c_spec }));
            continue;
        }
        let dir = RunDir::new(&args.run).specialist(phase);
        if !dir.exists() {
            crate::usage_bail!(
                "no specialist for critical phase {phase:?} at {} (train it with `routerlt train specialist`, or pass \
                 --self-route to collect with the generalist's own reference)",
                dir.display()
            );
        }
        // The frozen-specialist loader the evaluation uses, so collection and deployment run the same weights.
        out.push(crate::pipeline::components::load_specialist(&dir, device)?);
    }
    Ok(out)
}

/// `collect routing` on the embedded env of `args.env`.
pub fn routing(args: &RoutingStage) -> anyhow::Result<()> {
    check_routing(args)?;
    let sim_cfg = SimConfig { image_size: args.image_size, ..SimConfig::default() };
    let env = match args.env.make_env(&sim_cfg) {
        Ok(e) => e,
        Err(e) => crate::usage_bail!("{e}"),
    };
    routing_on(args, vec![env], false).map(drop)
}

/// `collect routing` on the endpoints of one remote env (all serving one spec; `args.env` and `args.image_size`
/// are not used, the cameras are the server's), one worker per endpoint through
/// [`routerlt_learn::router::collect_routing_endpoints`]: the routing dataset is bitwise the one of a single
/// endpoint, and an episode whose endpoint dies restarts from its reset on another (the retries and lost
/// endpoints are returned).
pub fn routing_remote(args: &RoutingStage, envs: Vec<Box<dyn Env + Send>>) -> anyhow::Result<SpreadStats> {
    check_routing(args)?;
    if envs.is_empty() {
        anyhow::bail!("no env endpoint to collect routing labels from");
    }
    routing_on(args, envs, true)
}

fn check_routing(args: &RoutingStage) -> anyhow::Result<()> {
    if args.entry_state.is_some() && args.entry_every == 0 {
        crate::usage_bail!("--entry-every 0 with --entry-state: no episode would start from the entry (use K ≥ 1)");
    }
    if args.episodes < 2 {
        crate::usage_bail!(
            "--episodes must be at least 2 (one training and one validation episode), got {}",
            args.episodes
        );
    }
    Ok(())
}

/// The body of [`routing`] and [`routing_remote`]: `envs` serve one spec; with `spread` the episodes are spread
/// over them, otherwise the single env runs them in order on this thread.
fn routing_on(
    args: &RoutingStage,
    mut envs: Vec<Box<dyn Env + Send>>,
    spread: bool,
) -> anyhow::Result<SpreadStats> {
    let spec = envs[0].spec().clone();
    if spec.critical_phases.is_empty() {
        crate::usage_bail!("env {} has no critical phase to route", spec.name);
    }
    let (vla_dir, enc_dir) = (RunDir::new(&args.run).vla(), RunDir::new(&args.run).encoder());
    for d in [&vla_dir, &enc_dir] {
        if !d.join("config.json").exists() {
            crate::usage_bail!("{} is missing (train stages 1 and 2 first)", d.display());
        }
    }
    let device = routerlt_learn::default_device();
    let load_generalist = || {
        EmbeddedGeneralist::load(&vla_dir, &enc_dir, &device)
            .with_context(|| format!("loading the generalist from {} + {}", vla_dir.display(), enc_dir.display()))
    };
    let mut generalist = load_generalist()?;
    // Loaded here also to refuse a missing specialist with a usage error before any worker starts.
    let mut owned = load_specialists(args, &spec.critical_phases, &device)?;
    let stride = (0.5 * f64::from(spec.control_hz)).round() as usize;
    let stride = stride.div_ceil(args.delta_r).max(1) * args.delta_r;
    let runtime = RuntimeConfig {
        delta_r: args.delta_r,
        c_vla: args.c_vla,
        c_spec: args.c_spec,
        window: 2,
        stride,
        latent_dim: generalist.spec().latent_dim,
        eta: StabilizerParams::default(),
        num_specialists: spec.critical_phases.len(),
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        hold_action: None,
    };
    let opts = CollectOptions {
        episodes: args.episodes,
        val_fraction: args.val_fraction,
        seed: args.seed,
        reset: ResetOptions::default(),
        tasks: args.task.clone(),
        entry: args.entry_state.clone().map(|p| (p, args.entry_every)),
    };
    let bar = ProgressBar::new(args.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} episodes {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix("routing");
    let (mut steps, mut successes) = (0u64, 0u64);
    // The paper's privileged routing on the cable task is the scripted end-effector-height rule (named by the
    // env's spec, so a served cable env routes as the embedded one).
    let cable = spec.name.parse::<routerlt_sim::Task>().ok() == Some(routerlt_sim::Task::CableInsertion);
    let selector_of = || -> Box<dyn PhaseSelector> {
        if cable {
            Box::new(RuleSelector::new(spec.critical_phases.len() + 1, |input| match input.privileged {
                Some(info) => routerlt_sim::height_rule_controller(input.observation, info),
                None => ControllerId::GENERALIST,
            }))
        } else {
            Box::new(PrivilegedSelector::from_spec(&spec))
        }
    };
    let mut on_episode = |_: usize, n: u64, ok: bool| {
        steps += n;
        successes += u64::from(ok);
        bar.inc(1);
        bar.set_message(format!("{steps} steps, {successes} successes"));
    };
    let (mut meta, rows, stats) = if spread {
        let n = envs.len();
        let slots = Mutex::new(envs.into_iter().map(Some).collect::<Vec<_>>());
        let invalid = |e: anyhow::Error| RouterError::Invalid(format!("{e:#}"));
        let make = |w: usize| -> Result<RoutingWorker, RouterError> {
            let env = slots.lock().unwrap()[w]
                .take()
                .ok_or_else(|| RouterError::Invalid(format!("env endpoint {w} was taken twice")))?;
            Ok(RoutingWorker {
                env,
                generalist: Box::new(load_generalist().map_err(invalid)?),
                specialists: load_specialists(args, &spec.critical_phases, &device).map_err(invalid)?,
                selector: selector_of(),
            })
        };
        collect_routing_endpoints(&make, n, &spec, &runtime, &opts, &mut on_episode)
            .map_err(|e| anyhow::anyhow!(e))?
    } else {
        let mut specialists: Vec<&mut dyn Specialist> =
            owned.iter_mut().map(|b| b.as_mut() as &mut dyn Specialist).collect();
        let (meta, rows) = collect_routing_with(
            envs[0].as_mut(),
            &runtime,
            &mut generalist,
            &mut specialists,
            selector_of().as_mut(),
            &opts,
            &mut on_episode,
        )
        .map_err(|e| anyhow::anyhow!(e))?;
        (meta, rows, SpreadStats::default())
    };
    bar.finish_and_clear();
    // The cameras the labels were collected at: the embedded env's, or the server's.
    meta.image_size = Some(spec.cameras.first().map_or(args.image_size, |c| c.width));
    let out = RunDir::new(&args.run).routing();
    write_routing_dataset(&out, &meta, &rows).map_err(|e| anyhow::anyhow!(e))?;
    println!(
        "routing dataset: {} episodes ({} train / {} val), {} steps, {} successes under privileged routing; wrote {}",
        args.episodes,
        meta.train_episodes,
        meta.val_episodes,
        rows.len(),
        successes,
        out.display()
    );
    if spread {
        println!("retries: {} (episodes restarted on another env endpoint)", stats.retries);
        for l in &stats.lost_endpoints {
            eprintln!("warning: lost an env endpoint: {l}");
        }
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn entries_replace_only_an_entries_file_and_only_with_force() {
        let d = tempfile::tempdir().unwrap();
        let usage = |p: &Path, force: bool| {
            let e = check_entries_out(p, force).unwrap_err();
            assert!(e.downcast_ref::<crate::UsageError>().is_some(), "{e}");
            e.to_string()
        };
        let fresh = d.path().join("entries.json");
        check_entries_out(&fresh, false).unwrap();
        let e = crate::pipeline::entries::EntryStates {
            source: "vla@10".into(),
            task: "pick-place".into(),
            phase: "pickup".into(),
            first_seed: crate::pipeline::entries::ENTRY_SEED_BASE,
            episodes: 1,
            offsets: vec![[0.0, 0.0, 0.05, 0.0]],
            items: vec!["butter".into()],
            seeds: vec![],
            steps: vec![],
            reset_options: vec![],
            image_size: None,
        };
        std::fs::write(&fresh, serde_json::to_string(&e).unwrap()).unwrap();
        assert!(usage(&fresh, false).contains("--force"));
        check_entries_out(&fresh, true).unwrap();
        let notes = d.path().join("notes.json");
        std::fs::write(&notes, b"{\"mine\": 1}").unwrap();
        assert!(usage(&notes, true).contains("not recorded entries"));
        assert!(usage(d.path(), true).contains("not recorded entries"));
        assert_eq!(std::fs::read(&notes).unwrap(), b"{\"mine\": 1}");
    }
}
