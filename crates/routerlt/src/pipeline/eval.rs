//! Evaluation of one method (`routerlt eval --run RUN --method M`, and `reproduce`'s evaluation stages): run it on
//! the held-out episodes of a task and append its entry to `RUN/report.json`, with the episode traces in
//! `RUN/traces/<method>-seed<S>.jsonl`.
//!
//! With the bridge (`--env libero:ADDR`, which the command connects) it evaluates on a remote scene (real LIBERO-Object through the bridge: the pick-place
//! protocol and the same held-out item cycle) and `--generalist smolvla:ADDR` routes a remote SmolVLA. A remote
//! generalist carries no trained RL-token encoder or specialists of this run, so with it only the methods that
//! need neither are available (`vla@K`, `oracle-self-route`; z_t is then the mean prefix token, which nothing
//! reads). Its late or failed calls are runtime faults, recorded in the trace.

use crate::pipeline::components::{Protocol, build, held_out_episodes};
use crate::pipeline::entries::{EntryMode, EntryStates, ReplayEnv};
use crate::pipeline::evaluate::{Components, evaluate, evaluate_endpoints, evaluate_parallel};
use crate::pipeline::method::Method;
use crate::pipeline::report::{self, MethodReport, Report, embedded_env, method_report};
use crate::pipeline::run_dir::RunDir;
use crate::usage_bail;
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use routerlt_core::Env as _;
use std::path::{Path, PathBuf};

/// `routerlt eval`'s typed configuration (and each evaluation stage of `reproduce`).
#[derive(Debug, Clone)]
pub struct EvalStage {
    /// Run directory holding the trained stages.
    pub run: PathBuf,
    /// Method (vla@K, oracle-self-route, oracle-rlt, routerlt, routerlt-relabel, routerlt-image-only,
    /// full-trajectory-rl).
    pub method: String,
    /// Embedded task.
    pub task: routerlt_sim::Task,
    /// Held-out episodes.
    pub episodes: usize,
    /// Seed of the first held-out episode (episode i uses SEED + i).
    pub episode_seed: u64,
    /// Training seed of the stack in RUN (recorded in the report).
    pub seed: u64,
    /// Cable-insertion protocol: operator-aligned | autonomous.
    pub protocol: Option<String>,
    /// Start every episode from a standardized phase-entry state (isolated evaluation; router bypassed).
    pub entry_state: Option<String>,
    /// With `--entry-state pickup` on pick-place: the recorded entries (`RUN/entries-pickup.json`, written by
    /// `routerlt collect entries`) that isolated episode j starts from, per `--entry-mode`.
    pub entry_offsets: Option<PathBuf>,
    /// How isolated episode j starts from the recorded entries: `replay` (entry j's own seed: RUN's VLA@10 runs up
    /// to its recorded entry step and hands over the live state; `--episode-seed` is unused) or `offset` (held-out
    /// episode j, arm at rest at the recorded TCP offset and yaw, fingers open). Both give the evaluated
    /// controller the env's full horizon from the entry.
    pub entry_mode: EntryMode,
    /// Camera size of the embedded env.
    pub image_size: u32,
    /// Evaluation threads on the embedded env (0 = one per core). The results do not depend on it, bitwise.
    pub workers: usize,
}

/// Components of `method` around a remote generalist: the constant or privileged selector with a
/// reference-replaying bank (the methods that need no trained component of the run).
pub fn remote_components(
    method: Method,
    spec: &routerlt_core::EnvSpec,
    proto: &Protocol,
    generalist: Box<dyn routerlt_core::Generalist>,
) -> anyhow::Result<(Components, routerlt_core::RuntimeConfig)> {
    use routerlt_core::{ConstantSelector, ControllerId, PhaseSelector, PrivilegedSelector, ReferenceSpecialist};
    let m = spec.critical_phases.len().max(1);
    let (c_vla, selector): (usize, Box<dyn PhaseSelector>) = match method {
        Method::Vla(k) => {
            (k, Box::new(ConstantSelector { num_controllers: m + 1, controller: ControllerId::GENERALIST }))
        }
        Method::OracleSelfRoute => (proto.c_vla, Box::new(PrivilegedSelector::from_spec(spec))),
        other => usage_bail!(
            "--method {other} needs an RL-token encoder and specialists trained on the remote generalist's prefix; \
             with --generalist only vla@K and oracle-self-route are available"
        ),
    };
    let cfg = routerlt_core::RuntimeConfig {
        delta_r: proto.delta_r,
        c_vla,
        c_spec: proto.c_spec,
        window: proto.window,
        stride: proto.stride,
        latent_dim: generalist.spec().latent_dim,
        eta: routerlt_core::StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: m,
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        hold_action: None,
    };
    let specialists = (0..m)
        .map(|_| Box::new(ReferenceSpecialist { chunk_len: proto.c_spec }) as Box<dyn routerlt_core::Specialist>)
        .collect();
    Ok((Components { generalist, specialists, selector, privileged_pose: None }, cfg))
}

/// A finished evaluation whose trace is still under a temporary name: [`Evaluated::record`] puts the trace and the
/// report entry in place together, so a failed or killed evaluation leaves the previous trace and entry intact.
#[derive(Debug)]
#[must_use = "an evaluation is only kept once it is recorded"]
pub struct Evaluated {
    /// The report entry.
    pub entry: MethodReport,
    trace: routerlt_data::AtomicFile,
}

impl Evaluated {
    /// Under the lock of `report` (`.report.json.lock`): move the trace into place and merge the entry (replacing an
    /// earlier one of the same method, seed and env; an entry of another env is kept). Two overlapping evaluations
    /// of one method thus leave the trace and the entry of the same (the later) run; of different methods or
    /// envs, both entries. `task` is the report's task when this evaluation creates it.
    pub fn record(self, report: &Path, task: &str, isolated: bool) -> anyhow::Result<MethodReport> {
        let _lock = lock_report(report)?;
        let path = self.trace.target().to_path_buf();
        self.trace.commit().with_context(|| format!("writing {}", path.display()))?;
        let entry = self.entry.clone();
        update_report_locked(report, task, |r| {
            let list = if isolated { &mut r.isolated } else { &mut r.methods };
            list.retain(|x| !(x.method == entry.method && x.seed == entry.seed && x.env == entry.env));
            list.push(entry);
        })?;
        Ok(self.entry)
    }
}

/// Evaluate a method on the held-out episodes of the embedded env; the trace (for `RUN/traces/`) and entry are
/// recorded by [`Evaluated::record`].
pub fn evaluate_method(args: &EvalStage) -> anyhow::Result<Evaluated> {
    evaluate_method_on(args, Remote::default())
}

/// What of an evaluation runs remotely, through the bridge: the connected env endpoints (each driven by its own
/// worker) and the remote generalist, connected once the env's spec is known (the caller checks it fits).
#[derive(Default)]
pub struct Remote<'a> {
    /// One connection per env endpoint (`--env libero:…`).
    pub envs: Option<Vec<routerlt_bridge::RemoteEnv>>,
    /// Connects the remote generalist (`--generalist smolvla:…`) to an env of this spec.
    #[allow(clippy::type_complexity)]
    pub generalist:
        Option<&'a dyn Fn(&routerlt_core::EnvSpec) -> anyhow::Result<Box<dyn routerlt_core::Generalist>>>,
}

/// [`evaluate_method`] on the embedded env or, per `remote`, on remote envs and/or with a remote generalist.
pub fn evaluate_method_on(args: &EvalStage, remote: Remote<'_>) -> anyhow::Result<Evaluated> {
    let (remote_envs, remote_generalist) = (remote.envs, remote.generalist);
    let on_remote_env = remote_envs.is_some();
    let method: Method = match args.method.parse() {
        Ok(m) => m,
        Err(e) => usage_bail!("--method: {e}"),
    };
    // Refuse nonsense before touching any file: a 0/0 entry or a wrapped seed would replace a good result.
    if args.episodes == 0 || args.episodes > 100_000 {
        usage_bail!("--episodes {}: must be in 1..=100000", args.episodes);
    }
    if args.episode_seed.checked_add(args.episodes as u64).is_none() {
        usage_bail!("--episode-seed {}: the last episode's seed would overflow u64", args.episode_seed);
    }
    if !on_remote_env
        && let Some(r) = read_report(&RunDir::new(&args.run).report()).ok().flatten()
        && r.task != args.task.name()
    {
        usage_bail!(
            "--task {}: {} holds results of {}; evaluate that task, or use another run directory",
            args.task,
            RunDir::new(&args.run).report().display(),
            r.task
        );
    }
    let sim = routerlt_sim::SimConfig { image_size: args.image_size, ..Default::default() };
    let make_embedded = || match args.task.make_env(&sim) {
        Ok(e) => Ok(e),
        Err(e) => usage_bail!("--task: {e}"),
    };
    let spec = match &remote_envs {
        Some(e) => e[0].spec().clone(),
        None => make_embedded()?.spec().clone(),
    };
    // LIBERO-Object is the pick-place analogue: same protocol, same held-out item cycle.
    let task = if on_remote_env { routerlt_sim::Task::PickPlace } else { args.task };
    let report_task = if on_remote_env { spec.name.as_str() } else { args.task.name() };
    let env_key = if on_remote_env { report::remote_env(&spec.name) } else { embedded_env(args.task.name()) };
    let proto = Protocol::for_task(task, spec.control_hz);
    // The entries are checked before any stage is loaded: a bad file is a usage error naming it.
    let entries = match &args.entry_offsets {
        Some(p) if args.entry_state.is_none() => usage_bail!("--entry-offsets {} needs --entry-state", p.display()),
        Some(p) => Some((EntryStates::read(p)?, p.clone())),
        None => None,
    };
    if let (Some((e, _)), Some(s)) = (&entries, &args.entry_state)
        && (e.phase != *s || e.task != task.name())
    {
        usage_bail!("--entry-offsets were recorded for {} / {}, not {task} / {s}", e.task, e.phase);
    }
    if let Some((_, path)) = &entries
        && args.entry_mode == EntryMode::Offset
        && task != routerlt_sim::Task::PickPlace
    {
        usage_bail!(
            "--entry-mode offset teleports pick-place's arm to a recorded offset; {} ({task}) is replayed: pass \
             --entry-mode replay",
            path.display()
        );
    }
    let replayed = match &entries {
        Some((e, path)) if args.entry_mode == EntryMode::Replay => {
            if on_remote_env || remote_generalist.is_some() {
                usage_bail!(
                    "--entry-mode replay runs RUN's generalist on the embedded env; use --entry-mode offset"
                );
            }
            if let Some(size) = e.image_size
                && size != args.image_size
            {
                usage_bail!(
                    "--image-size {}: {} was recorded at {size} px, and a replay must see the same images",
                    args.image_size,
                    path.display()
                );
            }
            let source: Method = match e.source.parse() {
                Ok(m) => m,
                Err(m) => usage_bail!("{}: `source`: {m}", path.display()),
            };
            let eps = match e.replay_episodes(path, args.episodes) {
                Ok(eps) => eps,
                Err(m) => usage_bail!("{m}"),
            };
            // A replay runs under the protocol its entries were recorded with; a different --protocol would
            // label the row with one protocol and measure another.
            if let Some(p) = &args.protocol
                && let Some((_, o)) = eps.iter().find(|(_, o)| o.protocol.as_ref() != Some(p))
            {
                usage_bail!(
                    "--protocol {p}: {} was recorded under protocol {}; record the entries with \
                     `collect entries --protocol {p}`",
                    path.display(),
                    o.protocol.as_deref().unwrap_or("(the env's default)")
                );
            }
            Some((eps, source))
        }
        _ => None,
    };
    // A remote generalist is one connection too, so its components are built here.
    let remote_comps = match remote_generalist {
        Some(connect) => Some(remote_components(method, &spec, &proto, connect(&spec)?)?),
        None => None,
    };
    let device = routerlt_learn::default_device();
    let local = || build(method, &args.run, task, &spec, &proto, &device);
    // The runtime configuration; building it here also fails early, on this thread, when a stage is missing.
    let rt_cfg = match &remote_comps {
        Some((_, cfg)) => cfg.clone(),
        None => local()?.1,
    };
    let mut episodes = held_out_episodes(task, args.episodes, args.episode_seed, args.protocol.as_deref());
    // The replay's source controller and its runtime, built from this run (checked here, on this thread).
    let replay = match (&entries, replayed) {
        (Some((e, path)), Some((eps, source))) => {
            episodes = eps;
            let cfg = build(source, &args.run, task, &spec, &proto, &device)?.1;
            Some((e, path, source, cfg))
        }
        (Some((e, _)), None) => {
            for (j, (_, o)) in episodes.iter_mut().enumerate() {
                o.entry_state.clone_from(&args.entry_state);
                e.apply(j, o);
            }
            None
        }
        (None, _) => {
            for (_, o) in &mut episodes {
                o.entry_state.clone_from(&args.entry_state);
            }
            None
        }
    };
    let entry_mode = match (&args.entry_state, &entries) {
        (None, _) => None,
        (Some(_), None) => Some("standardized".to_string()),
        (Some(_), Some(_)) => Some(args.entry_mode.as_str().to_string()),
    };
    let traces = RunDir::new(&args.run).traces();
    std::fs::create_dir_all(&traces)?;
    let suffix = entry_suffix(args.entry_state.as_deref(), entry_mode.as_deref());
    let trace_path = traces.join(trace_name(
        &format!("{method}{suffix}"),
        args.protocol.as_deref(),
        args.seed,
        &env_key,
        task.name(),
    ));
    let mut trace_file = routerlt_data::AtomicFile::create(&trace_path)
        .with_context(|| format!("creating a temporary for {}", trace_path.display()))?;
    let mut trace = std::io::BufWriter::new(trace_file.file());
    let pb = ProgressBar::new(episodes.len() as u64).with_style(
        ProgressStyle::with_template("{prefix:>24} [{bar:30}] {pos}/{len} episodes {elapsed}")
            .unwrap()
            .progress_chars("=> "),
    );
    pb.set_prefix(format!("{method}{suffix}"));
    let eval = match (remote_envs, remote_comps) {
        (None, None) => {
            let make = || -> anyhow::Result<(Box<dyn routerlt_core::Env>, Components)> {
                let env = make_embedded()?;
                let env: Box<dyn routerlt_core::Env> = match &replay {
                    Some((e, path, source, cfg)) => {
                        let comps = build(*source, &args.run, task, &spec, &proto, &device)?.0;
                        Box::new(ReplayEnv::new(env, comps, cfg.clone(), e, path)?)
                    }
                    None => env,
                };
                Ok((env, local()?.0))
            };
            evaluate_parallel(&make, &rt_cfg, &episodes, Some(&mut trace), &pb, args.workers)?
        }
        (Some(envs), None) => {
            let n = envs.len();
            let slots = std::sync::Mutex::new(envs.into_iter().map(Some).collect::<Vec<_>>());
            let make = |i: usize| -> anyhow::Result<(Box<dyn routerlt_core::Env>, Components)> {
                let env = slots.lock().unwrap()[i].take().context("an endpoint's connection was taken twice")?;
                Ok((Box::new(env), local()?.0))
            };
            evaluate_endpoints(&make, n, &rt_cfg, &episodes, Some(&mut trace), &pb)?
        }
        (envs, comps) => {
            let mut env: Box<dyn routerlt_core::Env> = match envs {
                Some(e) => Box::new(e.into_iter().next().context("no env endpoint")?),
                None => make_embedded()?,
            };
            let mut comps = match comps {
                Some((c, _)) => c,
                None => local()?.0,
            };
            evaluate(env.as_mut(), &mut comps, &rt_cfg, &episodes, Some(&mut trace), &pb)?
        }
    };
    pb.finish();
    std::io::Write::flush(&mut trace).with_context(|| format!("writing {}", trace_path.display()))?;
    drop(trace);
    let name = format!("{method}{suffix}");
    let mut entry = method_report(report_task, &name, args.seed, &spec.critical_phases, &eval, proto.tolerance);
    entry.entry_mode = entry_mode;
    entry.env = env_key;
    Ok(Evaluated { entry, trace: trace_file })
}

/// What an evaluated entry's method name adds for an isolated evaluation: `-entry-<phase>` from replayed
/// handovers (the default mode, so those names are the ones every earlier report has), `-entry-<phase>-<mode>` from
/// a teleported (`offset`) or the env's `standardized` entry. Two modes of one phase are two rows of a report and two
/// trace files, never one replacing the other.
pub fn entry_suffix(entry_state: Option<&str>, entry_mode: Option<&str>) -> String {
    match (entry_state, entry_mode) {
        (None, _) => String::new(),
        (Some(e), None | Some("replay")) => format!("-entry-{e}"),
        (Some(e), Some(mode)) => format!("-entry-{e}-{mode}"),
    }
}

/// The trace file of entry `name` at `seed` on `env` under `RUN/traces/`: `<name>-seed<S>.jsonl` on the embedded
/// env of the run's `task` (what the figures read), `<name>-seed<S>.<env>.jsonl` on any other env (`:` written as
/// `-`), so a remote evaluation never replaces the embedded trace of the same method. An evaluation under a named
/// `protocol` is `<name>@<protocol>-seed<S>…`: cable's operator-aligned and autonomous evaluations of one method are
/// two traces, not one overwriting the other.
pub fn trace_name(name: &str, protocol: Option<&str>, seed: u64, env: &str, task: &str) -> String {
    let name = match protocol {
        Some(p) => format!("{name}@{p}"),
        None => name.to_string(),
    };
    if env == embedded_env(task) {
        format!("{name}-seed{seed}.jsonl")
    } else {
        let slug: String =
            env.chars().map(|c| if c.is_ascii_alphanumeric() || "_-@.".contains(c) { c } else { '-' }).collect();
        format!("{name}-seed{seed}.{slug}.jsonl")
    }
}

fn lock_report(path: &Path) -> anyhow::Result<routerlt_data::FileLock> {
    routerlt_data::FileLock::acquire(path).with_context(|| format!("locking {}", path.display()))
}

/// Read-modify-write `report.json` atomically under its lock (created for `task` if missing).
pub fn update_report(path: &Path, task: &str, f: impl FnOnce(&mut Report)) -> anyhow::Result<()> {
    let _lock = lock_report(path)?;
    update_report_locked(path, task, f)
}

/// [`update_report`] for a caller that holds the lock (a second lock from this process would wait on itself).
fn update_report_locked(path: &Path, task: &str, f: impl FnOnce(&mut Report)) -> anyhow::Result<()> {
    let mut r = read_report(path)?.unwrap_or_else(|| Report { task: task.into(), ..Default::default() });
    f(&mut r);
    routerlt_data::atomic::write_atomic(path, serde_json::to_string_pretty(&r)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Read `report.json` if it exists.
pub fn read_report(path: &Path) -> anyhow::Result<Option<Report>> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(Some(Report::parse(&t).with_context(|| format!("parsing {}", path.display()))?)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}
