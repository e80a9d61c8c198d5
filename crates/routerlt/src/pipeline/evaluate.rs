//! Evaluation of one method: the same held-out episode seeds, in the same order, through the one runtime; the
//! methods differ only in the components plugged into it.

use indicatif::ProgressBar;
use routerlt_core::metrics::{self, RoutingSummary};
use routerlt_core::{
    ControllerId, Controllers, Env, EnvSpec, EpisodeSummary, EpisodeTrace, Generalist, PhaseSelector,
    ProvenanceReport, ResetOptions, RolloutError, Runtime, RuntimeConfig, Specialist, SpreadError, StageFlags,
    StepContext, TraceRecord, run_episode, spread_over_endpoints,
};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::sync::atomic::{AtomicUsize, Ordering};

/// The controllers a method plugs into the runtime.
pub struct Components {
    /// π_VLA + frozen encoder.
    pub generalist: Box<dyn Generalist>,
    /// The bank π_1 … π_M.
    pub specialists: Vec<Box<dyn Specialist>>,
    /// f_φ (learned, privileged or constant).
    pub selector: Box<dyn PhaseSelector>,
    /// Set when the specialists are the design table's privileged-pose learners: every episode's q_t then ends
    /// with the target pose ([`crate::pipeline::privileged`]). `None` for every deployable method.
    pub privileged_pose: Option<PrivilegedPose>,
}

/// What [`Components::run_episode`] needs to hand privileged-pose specialists their input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PrivilegedPose {
    /// The env's task (the one with a pose in `info.state`).
    pub task: routerlt_sim::Task,
    /// Width of the q_t the generalist was trained on (the env's own).
    pub generalist_proprio: usize,
}

impl Components {
    /// One episode of `env` through `rt` with these controllers (core's [`run_episode`] on a borrowed bank).
    pub fn run_episode(
        &mut self,
        env: &mut dyn Env,
        rt: &mut Runtime,
        seed: u64,
        opts: &ResetOptions,
        on_step: &mut dyn FnMut(&StepContext<'_>) -> bool,
    ) -> Result<EpisodeSummary, RolloutError> {
        let mut specs: Vec<&mut dyn Specialist> = self.specialists.iter_mut().map(|b| b.as_mut() as _).collect();
        // Privileged-pose specialists read the pose in q_t; the generalist keeps the q_t it was trained on.
        let (mut pose_env, mut stripped);
        let (env, generalist): (&mut dyn Env, &mut dyn Generalist) = match self.privileged_pose {
            Some(p) => {
                pose_env =
                    crate::pipeline::privileged::PoseInProprio::new(env, p.task).map_err(RolloutError::Env)?;
                stripped =
                    crate::pipeline::privileged::ProprioPrefix::new(self.generalist.as_mut(), p.generalist_proprio);
                (&mut pose_env, &mut stripped)
            }
            None => (env, self.generalist.as_mut()),
        };
        let mut ctl = Controllers { generalist, specialists: &mut specs, selector: self.selector.as_mut() };
        run_episode(env, rt, &mut ctl, seed, opts, on_step)
    }
}

/// One evaluated episode.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Reset seed.
    pub seed: u64,
    /// Executed steps.
    pub steps: u64,
    /// Stages reached.
    pub stages: StageFlags,
    /// Controller changes.
    pub switches: u32,
    /// Steps with a fault event.
    pub fault_steps: u32,
    /// Steps per fault kind (the trace's names: `clamped`, `bad_proposal`, …).
    #[serde(default)]
    pub faults: BTreeMap<String, u32>,
    /// Steps with a fault other than `clamped`: a ±1 action space under a regression head clamps routinely,
    /// while these mean something went wrong (a bad proposal or chunk, a hold, a non-finite latent or posterior).
    #[serde(default)]
    pub real_fault_steps: u32,
    /// c_t per executed step.
    pub controllers: Vec<ControllerId>,
    /// ȳ_t = g(y_t) per executed step (privileged).
    pub labels: Vec<ControllerId>,
    /// Privileged phase name at the last step.
    pub final_phase: Option<String>,
    /// The furthest privileged phase reached (phases are ordered): where a failed episode failed. An arm that
    /// reached the item, missed the grasp and rose again ends in "approach" but failed in "pickup".
    pub furthest_phase: Option<String>,
}

/// All episodes of one method.
#[derive(Clone, Debug, Default)]
pub struct MethodEval {
    /// Episodes in evaluation order.
    pub episodes: Vec<EpisodeRecord>,
    /// Provenance audit over the method's traces.
    pub provenance: ProvenanceReport,
    /// Episodes restarted from their reset on another endpoint because theirs failed mid-episode
    /// ([`evaluate_endpoints`]).
    pub retries: u64,
    /// Endpoints lost during the evaluation, each with the error that ended it.
    pub lost_endpoints: Vec<String>,
}

/// Builds one evaluation worker's own env and components (each worker thread calls it once).
pub type WorkerFactory<'a> = dyn Fn() -> anyhow::Result<(Box<dyn Env>, Components)> + Sync + 'a;

/// Episodes as evaluated: (index in the evaluation, record, trace).
type Evaluated = Vec<(usize, EpisodeRecord, EpisodeTrace)>;

/// Run the `(seed, reset options)` episodes through `comps` under `cfg`, in order, on this thread. Traces go to
/// `trace` as JSON lines (episode index = position).
pub fn evaluate(
    env: &mut dyn Env,
    comps: &mut Components,
    cfg: &RuntimeConfig,
    episodes: &[(u64, ResetOptions)],
    trace: Option<&mut dyn Write>,
    pb: &ProgressBar,
) -> anyhow::Result<MethodEval> {
    let done = drain(env, comps, cfg, episodes, &AtomicUsize::new(0), pb)?;
    finish(done, trace)
}

/// [`evaluate`] on `workers` threads (0 = one per available core), each with its own env and components from
/// `make`.
///
/// The result does not depend on `workers`, bitwise: the runtime reseeds every controller from the episode seed,
/// so an episode replays the same whichever worker runs it and whatever ran there before. Workers take the next
/// episode from a shared counter, because successes end early and fixed shards would leave a core idle.
pub fn evaluate_parallel(
    make: &WorkerFactory<'_>,
    cfg: &RuntimeConfig,
    episodes: &[(u64, ResetOptions)],
    trace: Option<&mut dyn Write>,
    pb: &ProgressBar,
    workers: usize,
) -> anyhow::Result<MethodEval> {
    let workers = match workers {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    }
    .clamp(1, episodes.len().max(1));
    let next = AtomicUsize::new(0);
    let work = || -> anyhow::Result<Evaluated> {
        let (mut env, mut comps) = make()?;
        drain(env.as_mut(), &mut comps, cfg, episodes, &next, pb)
    };
    if workers == 1 {
        return finish(work()?, trace);
    }
    let shards: Vec<anyhow::Result<Evaluated>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers).map(|_| s.spawn(work)).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("an evaluation worker panicked"))))
            .collect()
    });
    let mut done = Vec::with_capacity(episodes.len());
    for shard in shards {
        done.extend(shard?);
    }
    finish(done, trace)
}

/// Builds the env and components of endpoint `i`'s worker (called once, on that worker's thread).
pub type EndpointFactory<'a> = dyn Fn(usize) -> anyhow::Result<(Box<dyn Env>, Components)> + Sync + 'a;

/// Whether an episode's error is its env endpoint failing (a remote env's connection or server), after which the
/// episode can restart from its reset elsewhere; any other error (a runtime fault, a refused option) would fail
/// the same way on every endpoint.
fn is_endpoint_failure(e: &anyhow::Error) -> bool {
    matches!(e.downcast_ref::<RolloutError>(), Some(RolloutError::Env(routerlt_core::EnvError::Backend(_))))
}

/// [`evaluate`] spread over `endpoints` workers, one per env endpoint (worker `i`'s env and components from
/// `make(i)`), through core's [`spread_over_endpoints`].
///
/// The result is bitwise the one of a single endpoint: episodes are reseeded at reset and put back in evaluation
/// order. An endpoint that fails (its env's backend errs: the server died, the connection dropped) ends its
/// worker; the episode it was running restarts from its reset on another endpoint, counted in
/// [`MethodEval::retries`]. The evaluation completes while one endpoint lives, and fails, naming every
/// endpoint's error, when none does. Any other error fails it at once.
pub fn evaluate_endpoints(
    make: &EndpointFactory<'_>,
    endpoints: usize,
    cfg: &RuntimeConfig,
    episodes: &[(u64, ResetOptions)],
    trace: Option<&mut dyn Write>,
    pb: &ProgressBar,
) -> anyhow::Result<MethodEval> {
    let start = |w: usize| -> anyhow::Result<_> {
        let (env, comps) = make(w)?;
        let spec = env.spec().clone();
        Ok((env, comps, spec, Runtime::new(cfg.clone())?))
    };
    let run = |(env, comps, spec, rt): &mut (Box<dyn Env>, Components, EnvSpec, Runtime), i: usize| {
        let (seed, opts) = &episodes[i];
        run_one(env.as_mut(), spec, rt, comps, i, *seed, opts)
    };
    let mut done: Evaluated = Vec::with_capacity(episodes.len());
    let mut sink = |i: usize, (rec, ep_trace): (EpisodeRecord, EpisodeTrace)| -> anyhow::Result<()> {
        done.push((i, rec, ep_trace));
        pb.inc(1);
        Ok(())
    };
    let stats = spread_over_endpoints(endpoints, episodes.len(), &start, &run, &is_endpoint_failure, &mut sink)
        .map_err(|e| match e {
            SpreadError::Failed { episode: Some(i), error } => {
                error.context(format!("episode {i} (seed {})", episodes[i].0))
            }
            SpreadError::Failed { episode: None, error } => error,
            all_lost => anyhow::anyhow!("{all_lost}"),
        })?;
    let mut out = finish(done, trace)?;
    out.retries = stats.retries;
    out.lost_endpoints = stats.lost_endpoints;
    Ok(out)
}

/// Run episodes, taking the next index from `next`, until none is left.
fn drain(
    env: &mut dyn Env,
    comps: &mut Components,
    cfg: &RuntimeConfig,
    episodes: &[(u64, ResetOptions)],
    next: &AtomicUsize,
    pb: &ProgressBar,
) -> anyhow::Result<Evaluated> {
    let spec = env.spec().clone();
    let mut rt = Runtime::new(cfg.clone())?;
    let mut done = Vec::new();
    loop {
        let i = next.fetch_add(1, Ordering::Relaxed);
        let Some((seed, opts)) = episodes.get(i) else { return Ok(done) };
        let (rec, ep_trace) = run_one(env, &spec, &mut rt, comps, i, *seed, opts)?;
        done.push((i, rec, ep_trace));
        pb.inc(1);
    }
}

/// Put the episodes in evaluation order, write their traces and audit their provenance.
fn finish(mut done: Evaluated, mut trace: Option<&mut dyn Write>) -> anyhow::Result<MethodEval> {
    done.sort_by_key(|(i, ..)| *i);
    let mut out = MethodEval::default();
    let mut all = EpisodeTrace::default();
    for (_, rec, mut ep_trace) in done {
        if let Some(w) = trace.as_deref_mut() {
            ep_trace.write_jsonl(w)?;
        }
        all.records.append(&mut ep_trace.records);
        out.episodes.push(rec);
    }
    out.provenance = all.verify_provenance();
    Ok(out)
}

/// One episode (index `i` of the evaluation) through `comps`.
fn run_one(
    env: &mut dyn Env,
    spec: &EnvSpec,
    rt: &mut Runtime,
    comps: &mut Components,
    i: usize,
    seed: u64,
    opts: &ResetOptions,
) -> anyhow::Result<(EpisodeRecord, EpisodeTrace)> {
    let mut rec = EpisodeRecord { seed, ..Default::default() };
    let mut furthest: Option<u32> = None;
    let mut ep_trace = EpisodeTrace::default();
    let summary = comps.run_episode(env, rt, seed, opts, &mut |ctx| {
        let phase = ctx.info.privileged_phase;
        rec.controllers.push(ctx.output.controller);
        rec.labels.push(phase.map_or(ControllerId::GENERALIST, |p| spec.controller_of_phase(p)));
        let name = phase.and_then(|p| spec.phase_names.get(p as usize).cloned());
        rec.final_phase.clone_from(&name);
        furthest = furthest.max(phase);
        ep_trace.push(TraceRecord::new(
            i as u64,
            ctx.output,
            ctx.posterior,
            ctx.action,
            ctx.step.reward,
            ctx.step.terminated || ctx.step.truncated,
            name,
        ));
        true
    })?;
    rec.furthest_phase = furthest.and_then(|p| spec.phase_names.get(p as usize).cloned());
    rec.steps = summary.steps;
    rec.stages = summary.stages;
    rec.switches = summary.switches;
    rec.fault_steps = summary.fault_steps;
    for r in &ep_trace.records {
        for f in &r.faults {
            *rec.faults.entry(f.clone()).or_default() += 1;
        }
        rec.real_fault_steps += u32::from(r.faults.iter().any(|f| f != "clamped"));
    }
    Ok((rec, ep_trace))
}

/// Routing statistics for one specialist: strict (k = 0) and near-boundary (k = tolerance).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SpecialistRouting {
    /// Specialist id (1-based, as in 𝒞).
    pub controller: ControllerId,
    /// Privileged critical phase it owns.
    pub phase: String,
    /// The tolerance used for `near_boundary`.
    pub tolerance: usize,
    /// k = 0.
    pub strict: RoutingSummary,
    /// k = tolerance.
    pub near_boundary: RoutingSummary,
    /// Failed episodes in which this phase never completed.
    pub never_completed: u64,
}

/// Routing analysis of a method over its episodes.
pub fn routing_analysis(
    episodes: &[EpisodeRecord],
    critical_phases: &[String],
    tolerance: usize,
) -> Vec<SpecialistRouting> {
    critical_phases
        .iter()
        .enumerate()
        .map(|(k, phase)| {
            let c = ControllerId::specialist(k);
            let per = |tol| {
                let eps: Vec<_> =
                    episodes.iter().map(|e| metrics::routing_episode(&e.controllers, &e.labels, c, tol)).collect();
                metrics::summarize_routing(&eps)
            };
            let never_completed =
                episodes.iter().filter(|e| !e.stages.success && !phase_completed(phase, &e.stages)).count() as u64;
            SpecialistRouting {
                controller: c,
                phase: phase.clone(),
                tolerance,
                strict: per(0),
                near_boundary: per(tolerance),
                never_completed,
            }
        })
        .collect()
}

/// Whether a critical phase was completed, from the stage flags.
pub fn phase_completed(phase: &str, s: &StageFlags) -> bool {
    match phase {
        "pickup" => s.picked,
        "insertion" => s.inserted,
        _ => s.success,
    }
}

/// Reads one stage flag.
pub type StageFlag = fn(&StageFlags) -> bool;

/// Per-task stage names and how to read them from the flags (report keys).
pub fn stage_names(task: &str) -> Vec<(&'static str, StageFlag)> {
    let pickup: StageFlag = |s| s.picked;
    let fixture: StageFlag = |s| s.at_fixture;
    let inserted: StageFlag = |s| s.inserted;
    if task.starts_with("cable") {
        vec![("pickup", pickup), ("fixture", fixture), ("insertion", inserted)]
    } else {
        vec![("pickup", pickup)]
    }
}

/// Histogram of the phase in which failed episodes failed: the furthest privileged phase each reached.
pub fn failure_phases(episodes: &[EpisodeRecord]) -> BTreeMap<String, u64> {
    phase_histogram(episodes, |e| &e.furthest_phase)
}

/// Histogram of the privileged phase in which failed episodes ended (the last step's phase).
pub fn final_phases(episodes: &[EpisodeRecord]) -> BTreeMap<String, u64> {
    phase_histogram(episodes, |e| &e.final_phase)
}

fn phase_histogram(episodes: &[EpisodeRecord], f: fn(&EpisodeRecord) -> &Option<String>) -> BTreeMap<String, u64> {
    let mut h = BTreeMap::new();
    for e in episodes.iter().filter(|e| !e.stages.success) {
        *h.entry(f(e).clone().unwrap_or_else(|| "none".into())).or_insert(0) += 1;
    }
    h
}

/// Read one trace file; an unreadable file or line is a usage error naming it.
pub fn read_trace(path: &std::path::Path) -> anyhow::Result<EpisodeTrace> {
    let f = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) => crate::usage_bail!("cannot open trace {}: {e}", path.display()),
    };
    match EpisodeTrace::read_jsonl(&mut std::io::BufReader::new(f)) {
        Ok(t) => Ok(t),
        Err(e) => crate::usage_bail!("{}: {e}", path.display()),
    }
}

/// The episodes of a trace file as [`routing_analysis`] reads them: c_t and ȳ_t = g(y_t) per step, where g gives
/// `critical[k]` to π_{k+1} and every other phase to the generalist (what [`EnvSpec::controller_of_phase`] gives at
/// evaluation). A trace holds no stage flags, seeds or fault counts: those stay at their defaults.
pub fn routing_episodes_from_trace(
    path: &std::path::Path,
    critical: &[String],
) -> anyhow::Result<Vec<EpisodeRecord>> {
    let trace = read_trace(path)?;
    let episodes = routerlt_learn::router::episodes_from_trace(&trace.records, &path.display().to_string())?;
    let g = |p: &Option<String>| {
        p.as_ref()
            .and_then(|n| critical.iter().position(|c| c == n))
            .map_or(ControllerId::GENERALIST, ControllerId::specialist)
    };
    Ok(episodes
        .into_iter()
        .map(|e| EpisodeRecord {
            steps: e.controllers.len() as u64,
            labels: e.phases.iter().map(g).collect(),
            controllers: e.controllers,
            ..Default::default()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use routerlt_core::{ActionChunk, ControllerError, Encoding, GeneralistSpec, Observation, PrefixTokens};
    use routerlt_core::{PrivilegedSelector, ReferenceSpecialist, StabilizerParams};

    /// A generalist that proposes seeded random chunks, reseeded per episode as the trait asks.
    struct Jitter(ChaCha8Rng);

    impl Generalist for Jitter {
        fn spec(&self) -> GeneralistSpec {
            GeneralistSpec { horizon: 10, action_dim: 7, latent_dim: 2 }
        }
        fn reset(&mut self, seed: u64) {
            self.0 = ChaCha8Rng::seed_from_u64(seed);
        }
        fn encode(&mut self, _o: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
            out.prefix = PrefixTokens { len: 1, dim: 2, data: vec![0.0; 2] };
            out.z = vec![self.0.random_range(-1.0..1.0), 0.0];
            Ok(())
        }
        fn propose(
            &mut self,
            _o: &Observation,
            _e: &Encoding,
            out: &mut ActionChunk,
        ) -> Result<(), ControllerError> {
            let data = (0..10 * 7).map(|_| self.0.random_range(-1.0..1.0)).collect();
            *out = ActionChunk::new(7, data).expect("10 rows of 7");
            Ok(())
        }
    }

    fn sim() -> routerlt_sim::SimConfig {
        routerlt_sim::SimConfig { image_size: 16, ..Default::default() }
    }

    fn make() -> anyhow::Result<(Box<dyn Env>, Components)> {
        let env = routerlt_sim::make_env("pick-place", &sim())?;
        let selector = Box::new(PrivilegedSelector::from_spec(env.spec()));
        let comps = Components {
            generalist: Box::new(Jitter(ChaCha8Rng::seed_from_u64(0))),
            specialists: vec![Box::new(ReferenceSpecialist { chunk_len: 5 })],
            selector,
            privileged_pose: None,
        };
        Ok((env, comps))
    }

    fn runtime_config(spec: &routerlt_core::EnvSpec) -> RuntimeConfig {
        RuntimeConfig {
            delta_r: 1,
            c_vla: 10,
            c_spec: 5,
            window: 2,
            stride: 10,
            latent_dim: 2,
            eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
            num_specialists: 1,
            action_low: spec.action_low.clone(),
            action_high: spec.action_high.clone(),
            hold_action: None,
        }
    }

    #[test]
    fn parallel_evaluation_matches_serial_bitwise_in_episode_order() {
        let cfg = runtime_config(make().unwrap().0.spec());
        let episodes: Vec<(u64, ResetOptions)> = (0..5).map(|i| (77 + i, ResetOptions::default())).collect();
        let pb = ProgressBar::hidden();
        let mut serial_trace = Vec::new();
        let (mut env, mut comps) = make().unwrap();
        let serial = evaluate(env.as_mut(), &mut comps, &cfg, &episodes, Some(&mut serial_trace), &pb).unwrap();
        for workers in [1, 3] {
            let mut trace = Vec::new();
            let par = evaluate_parallel(&make, &cfg, &episodes, Some(&mut trace), &pb, workers).unwrap();
            assert_eq!(par.episodes, serial.episodes, "{workers} workers");
            assert_eq!(trace, serial_trace, "{workers} workers: traces differ");
            assert_eq!(par.provenance, serial.provenance);
        }
        let seeds: Vec<u64> = serial.episodes.iter().map(|e| e.seed).collect();
        assert_eq!(seeds, vec![77, 78, 79, 80, 81]);
        assert!(serial.episodes.iter().all(|e| e.steps > 0));
    }

    #[test]
    fn a_worker_that_cannot_be_built_is_an_error_not_a_panic() {
        let cfg = runtime_config(make().unwrap().0.spec());
        let episodes = vec![(1, ResetOptions::default()); 3];
        let fail = || -> anyhow::Result<(Box<dyn Env>, Components)> { anyhow::bail!("no generalist in RUN/vla") };
        let e = evaluate_parallel(&fail, &cfg, &episodes, None, &ProgressBar::hidden(), 2).unwrap_err();
        assert!(e.to_string().contains("RUN/vla"), "{e}");
    }
}
