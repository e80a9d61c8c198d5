//! Routing-label collection (paper §III-F, stage 4): rollouts under privileged routing with the specialists
//! frozen, recording z_t, ȳ_t = g(y_t) and y_t at every step, split into train / validation by episode.
//!
//! Generic over core's traits — any [`Env`], [`Generalist`] and [`Specialist`]s — so the same code collects
//! from the embedded benchmark, a remote LIBERO or scripted stand-ins in tests. The runtime routes with core's
//! [`PrivilegedSelector`] through the ordinary stabilizer with η = (0.5, 0.5, 1, 1, 0), which follows the one-hot
//! privileged posterior at every decision: the data are the states the privileged-routed system actually
//! visits, with its real handoffs.
//!
//! [`label_rollouts`] is the labelling loop itself, shared with the relabel rounds (`super::relabel`), which run
//! it under the deployed RouteRLT instead of privileged routing.
//!
//! z_t is recorded at the steps where the runtime encoded the current observation (every decision, and refills);
//! at other steps the row's `z` is empty, because the runtime's latest encoding there belongs to an earlier
//! observation and recording it would mislabel it.

use super::{ROUTING_FORMAT, RouterError, RoutingMeta, RoutingRow, RowSource, Split, router_bail};
use routerlt_core::{
    ControllerId, Controllers, Env, EnvSpec, Generalist, PhaseSelector, PrivilegedSelector, ResetOptions, Runtime,
    RuntimeConfig, Specialist, SpreadError, SpreadStats, StabilizerParams, run_episode, spread_over_endpoints,
};

/// What to collect.
#[derive(Clone, Debug, PartialEq)]
pub struct CollectOptions {
    /// Episodes in total.
    pub episodes: usize,
    /// Fraction of episodes for validation (at least one of each split).
    pub val_fraction: f64,
    /// Episode i is reset with seed `seed + i`.
    pub seed: u64,
    /// Reset options of every episode.
    pub reset: ResetOptions,
    /// Task variants taken in turn, episode by episode (empty: `reset.task` throughout).
    pub tasks: Vec<String>,
    /// Every `entry_every`-th episode (i mod K = K − 1; 0: none) starts from the env's standardized entry state
    /// of this phase (reset option `entry_state`) instead of a full reset. For a generalist that never reaches a
    /// critical phase on its own (the tiny CI profile's), so both splits still hold decisions of its specialist.
    pub entry: Option<(String, usize)>,
}

/// The reset options of routing episode `i`: the task variant in turn, and the entry state where `opts.entry`
/// says so.
fn episode_reset(opts: &CollectOptions, i: usize) -> ResetOptions {
    let mut r = opts.reset.for_episode(&opts.tasks, i as u64);
    if let Some((phase, every)) = &opts.entry
        && *every > 0
        && i % every == every - 1
    {
        r.entry_state = Some(phase.clone());
    }
    r
}

/// Which episodes are validation: the last ⌈N · fraction⌉ (at least 1, at most N − 1). Splitting by a contiguous
/// block of seeds keeps the split a pure function of (N, fraction).
pub fn split_of(i: usize, episodes: usize, val_fraction: f64) -> Split {
    let n_val = ((episodes as f64 * val_fraction).ceil() as usize).clamp(1, episodes.saturating_sub(1).max(1));
    if i + n_val >= episodes { Split::Val } else { Split::Train }
}

/// Run the rollouts under core's [`PrivilegedSelector`] (p_t = one-hot g(y_t)). `runtime` fixes Δ_r, C_VLA, C, W,
/// Δ and the action bounds; its η and M are replaced by the privileged-routing values. `on_episode` sees
/// (episode index, steps, success) for progress reporting.
pub fn collect_routing(
    env: &mut dyn Env,
    runtime: &RuntimeConfig,
    generalist: &mut dyn Generalist,
    specialists: &mut [&mut dyn Specialist],
    opts: &CollectOptions,
    on_episode: &mut dyn FnMut(usize, u64, bool),
) -> Result<(RoutingMeta, Vec<RoutingRow>), RouterError> {
    let mut selector = PrivilegedSelector::from_spec(env.spec());
    collect_routing_with(env, runtime, generalist, specialists, &mut selector, opts, on_episode)
}

/// [`collect_routing`] with another oracle selector (the cable task's privileged routing is the scripted
/// end-effector-height rule). Labels are always ȳ_t = g(y_t) from the env's privileged phase.
pub fn collect_routing_with(
    env: &mut dyn Env,
    runtime: &RuntimeConfig,
    generalist: &mut dyn Generalist,
    specialists: &mut [&mut dyn Specialist],
    selector: &mut dyn PhaseSelector,
    opts: &CollectOptions,
    on_episode: &mut dyn FnMut(usize, u64, bool),
) -> Result<(RoutingMeta, Vec<RoutingRow>), RouterError> {
    let spec = env.spec().clone();
    let (cfg, plan) = routing_plan(&spec, runtime, generalist.spec().latent_dim, opts)?;
    check_bank(&spec, specialists.len(), selector.num_controllers())?;
    let mut rt = routing_runtime(&cfg)?;
    let mut rows = Vec::new();
    label_rollouts(
        env,
        &mut rt,
        generalist,
        specialists,
        selector,
        &plan,
        RowSource::Privileged,
        &mut rows,
        &mut |i, o| on_episode(i, o.steps, o.success),
    )?;
    Ok((routing_meta(&spec, &cfg, opts), rows))
}

/// One worker of [`collect_routing_endpoints`]: its env endpoint and its own copy of the frozen controllers.
pub struct RoutingWorker {
    /// The env (one endpoint).
    pub env: Box<dyn Env>,
    /// The frozen generalist.
    pub generalist: Box<dyn Generalist>,
    /// The frozen specialists, in critical-phase order.
    pub specialists: Vec<Box<dyn Specialist>>,
    /// The oracle selector ([`PrivilegedSelector`], or the cable task's height rule).
    pub selector: Box<dyn PhaseSelector>,
}

/// [`collect_routing_with`] spread over `endpoints` env endpoints of `spec`, one worker each (built by `make(i)`
/// on its own thread), through core's [`spread_over_endpoints`]. `runtime.latent_dim` is the generalist's d_z.
///
/// The dataset is bitwise the one of a single endpoint: an episode is reseeded at its reset and its rows are put
/// back in episode order. An episode whose env backend fails ([`RouterError::is_env_backend_failure`]) restarts
/// from its reset on another endpoint, counted in the returned [`SpreadStats`]; the collection completes while
/// one endpoint lives. `on_episode` sees (episode index, steps, success) in completion order.
pub fn collect_routing_endpoints(
    make: &(dyn Fn(usize) -> Result<RoutingWorker, RouterError> + Sync),
    endpoints: usize,
    spec: &EnvSpec,
    runtime: &RuntimeConfig,
    opts: &CollectOptions,
    on_episode: &mut (dyn FnMut(usize, u64, bool) + Send),
) -> Result<(RoutingMeta, Vec<RoutingRow>, SpreadStats), RouterError> {
    let (cfg, plan) = routing_plan(spec, runtime, runtime.latent_dim, opts)?;
    let start = |w: usize| -> Result<(RoutingWorker, Runtime), RouterError> {
        let worker = make(w)?;
        if worker.env.spec() != spec {
            router_bail!(
                "env endpoint {w} serves {:?}, not {:?} (every endpoint must serve one env)",
                worker.env.spec().name,
                spec.name
            );
        }
        if worker.generalist.spec().latent_dim != cfg.latent_dim {
            router_bail!(
                "worker {w}'s generalist has d_z = {}, expected {}",
                worker.generalist.spec().latent_dim,
                cfg.latent_dim
            );
        }
        check_bank(spec, worker.specialists.len(), worker.selector.num_controllers())?;
        Ok((worker, routing_runtime(&cfg)?))
    };
    let run = |(w, rt): &mut (RoutingWorker, Runtime),
               i: usize|
     -> Result<(Vec<RoutingRow>, RolloutOutcome), RouterError> {
        let mut specs: Vec<&mut dyn Specialist> = w.specialists.iter_mut().map(|b| b.as_mut() as _).collect();
        let (mut rows, mut outcome) = (Vec::new(), RolloutOutcome::default());
        label_rollouts(
            w.env.as_mut(),
            rt,
            w.generalist.as_mut(),
            &mut specs,
            w.selector.as_mut(),
            &plan[i..=i],
            RowSource::Privileged,
            &mut rows,
            &mut |_, o| outcome = o.clone(),
        )?;
        Ok((rows, outcome))
    };
    let mut done = std::collections::BTreeMap::new();
    let mut sink = |i: usize, (rows, o): (Vec<RoutingRow>, RolloutOutcome)| -> Result<(), RouterError> {
        on_episode(i, o.steps, o.success);
        done.insert(i, rows);
        Ok(())
    };
    let stats =
        spread_over_endpoints(endpoints, plan.len(), &start, &run, &RouterError::is_env_backend_failure, &mut sink)
            .map_err(|e| match e {
                SpreadError::Failed { error, .. } => error,
                all_lost => RouterError::Invalid(all_lost.to_string()),
            })?;
    let rows = done.into_values().flatten().collect();
    Ok((routing_meta(spec, &cfg, opts), rows, stats))
}

/// Check `opts` against `spec` and build the privileged-routing runtime configuration (η = (0.5, 0.5, 1, 1, 0),
/// one specialist per critical phase, d_z) and the labelled episodes.
fn routing_plan(
    spec: &EnvSpec,
    runtime: &RuntimeConfig,
    d_z: usize,
    opts: &CollectOptions,
) -> Result<(RuntimeConfig, Vec<LabelledEpisode>), RouterError> {
    if spec.critical_phases.is_empty() {
        router_bail!("env {} defines no critical phase: there is nothing to route", spec.name);
    }
    if opts.seed.checked_add(opts.episodes as u64).is_none() {
        router_bail!("seed {}: the last routing episode's seed would overflow u64", opts.seed);
    }
    if opts.episodes < 2 {
        router_bail!("routing collection needs at least 2 episodes (one per split), got {}", opts.episodes);
    }
    if !(opts.val_fraction > 0.0 && opts.val_fraction < 1.0) {
        router_bail!("validation fraction {} must lie strictly between 0 and 1", opts.val_fraction);
    }
    let mut cfg = runtime.clone();
    cfg.eta = StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 };
    cfg.num_specialists = spec.critical_phases.len();
    cfg.latent_dim = d_z;
    routing_runtime(&cfg)?;
    let plan = (0..opts.episodes)
        .map(|i| LabelledEpisode {
            episode: i as u64,
            seed: opts.seed + i as u64,
            reset: episode_reset(opts, i),
            split: split_of(i, opts.episodes, opts.val_fraction),
        })
        .collect();
    Ok((cfg, plan))
}

fn routing_runtime(cfg: &RuntimeConfig) -> Result<Runtime, RouterError> {
    Runtime::new(cfg.clone()).map_err(|e| RouterError::Invalid(format!("runtime config: {}", e.message())))
}

/// The bank routes `spec`: one specialist per critical phase, and a selector over the bank and the generalist.
fn check_bank(spec: &EnvSpec, specialists: usize, selector_controllers: usize) -> Result<(), RouterError> {
    if specialists != spec.critical_phases.len() {
        router_bail!(
            "env {} has {} critical phases ({:?}) but {} specialists were given",
            spec.name,
            spec.critical_phases.len(),
            spec.critical_phases,
            specialists
        );
    }
    if selector_controllers != specialists + 1 {
        router_bail!("the routing selector has {selector_controllers} controllers, the bank {}", specialists + 1);
    }
    Ok(())
}

fn routing_meta(spec: &EnvSpec, cfg: &RuntimeConfig, opts: &CollectOptions) -> RoutingMeta {
    let n_val = (0..opts.episodes).filter(|&i| split_of(i, opts.episodes, opts.val_fraction) == Split::Val).count();
    RoutingMeta {
        format: ROUTING_FORMAT.to_string(),
        env: spec.name.clone(),
        phase_names: spec.phase_names.clone(),
        critical_phases: spec.critical_phases.clone(),
        control_hz: spec.control_hz,
        delta_r: cfg.delta_r,
        d_z: cfg.latent_dim,
        controllers: cfg.num_specialists + 1,
        train_episodes: opts.episodes - n_val,
        val_episodes: n_val,
        seed: opts.seed,
        tasks: opts.tasks.clone(),
        image_size: None,
        relabel: Vec::new(),
        rounds: Vec::new(),
    }
}

/// One rollout to label: its episode index in the routing dataset, reset seed and options, and split.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelledEpisode {
    /// Episode index in the dataset (unique across the privileged set and every relabel round).
    pub episode: u64,
    /// Reset seed.
    pub seed: u64,
    /// Reset options.
    pub reset: ResetOptions,
    /// The episode's split.
    pub split: Split,
}

/// What one labelled rollout did: for progress, and for the routing statistics of the selector that ran it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RolloutOutcome {
    /// Executed steps.
    pub steps: u64,
    /// Full-task success.
    pub success: bool,
    /// c_t per executed step.
    pub controllers: Vec<ControllerId>,
    /// ȳ_t = g(y_t) per executed step.
    pub labels: Vec<ControllerId>,
}

/// The labelling of every routing dataset: run `episodes` through `rt` with whatever selector and η it was
/// built with (privileged routing for `collect routing`, the deployed RouteRLT for a relabel round) and append
/// one row per executed step, labelled ȳ_t = g(y_t) with the privileged phase of the state the rollout reached,
/// with z_t where the runtime encoded o_t. `on_episode` sees (position in `episodes`, outcome).
#[allow(clippy::too_many_arguments)]
pub fn label_rollouts(
    env: &mut dyn Env,
    rt: &mut Runtime,
    generalist: &mut dyn Generalist,
    specialists: &mut [&mut dyn Specialist],
    selector: &mut dyn PhaseSelector,
    episodes: &[LabelledEpisode],
    source: RowSource,
    rows: &mut Vec<RoutingRow>,
    on_episode: &mut dyn FnMut(usize, &RolloutOutcome),
) -> Result<(), RouterError> {
    let spec = env.spec().clone();
    let d_z = generalist.spec().latent_dim;
    for (i, ep) in episodes.iter().enumerate() {
        let mut ctl =
            Controllers { generalist: &mut *generalist, specialists: &mut *specialists, selector: &mut *selector };
        let mut bad: Option<String> = None;
        let mut outcome = RolloutOutcome::default();
        let e = ep.episode;
        let summary = run_episode(env, rt, &mut ctl, ep.seed, &ep.reset, &mut |ctx| {
            let t = ctx.output.t;
            let fresh = ctx.encoding.t == t && ctx.encoding.z.len() == d_z;
            if ctx.output.decision && !fresh && bad.is_none() {
                bad = Some(format!("episode {e} step {t}: the runtime made a decision without encoding o_t"));
            }
            let phase = ctx.info.privileged_phase;
            let label = phase.map_or(ControllerId::GENERALIST, |p| spec.controller_of_phase(p));
            outcome.controllers.push(ctx.output.controller);
            outcome.labels.push(label);
            rows.push(RoutingRow {
                episode: e,
                t,
                z: if fresh { ctx.encoding.z.clone() } else { Vec::new() },
                label: label.0,
                privileged_phase: phase,
                split: ep.split,
                source,
            });
            true
        })
        .map_err(|source| RouterError::Rollout { episode: e, seed: ep.seed, source })?;
        if let Some(b) = bad {
            return Err(RouterError::Invalid(b));
        }
        outcome.steps = summary.steps;
        outcome.success = summary.stages.success;
        on_episode(i, &outcome);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kth_routing_episode_starts_from_the_entry_state() {
        let mut opts = CollectOptions {
            episodes: 6,
            val_fraction: 0.25,
            seed: 0,
            reset: ResetOptions::default(),
            tasks: vec!["a".into(), "b".into()],
            entry: None,
        };
        assert!((0..6).all(|i| episode_reset(&opts, i).entry_state.is_none()));
        opts.entry = Some(("pickup".into(), 2));
        let entries: Vec<bool> = (0..6).map(|i| episode_reset(&opts, i).entry_state.is_some()).collect();
        assert_eq!(entries, [false, true, false, true, false, true]);
        assert_eq!(episode_reset(&opts, 3).task.as_deref(), Some("b"), "the task variant still takes its turn");
        opts.entry = Some(("pickup".into(), 0));
        assert!((0..6).all(|i| episode_reset(&opts, i).entry_state.is_none()));
    }

    #[test]
    fn split_is_a_contiguous_tail_with_both_sides_non_empty() {
        let s: Vec<_> = (0..10).map(|i| split_of(i, 10, 0.2)).collect();
        assert_eq!(s.iter().filter(|x| **x == Split::Val).count(), 2);
        assert_eq!(s[9], Split::Val);
        assert_eq!(s[7], Split::Train);
        assert_eq!(split_of(0, 2, 0.9), Split::Train);
        assert_eq!(split_of(1, 2, 0.01), Split::Val);
    }
}
