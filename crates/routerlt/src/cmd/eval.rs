//! `routerlt eval --run RUN --method M`: evaluate a method on the held-out episodes of a task and append its
//! entry to `RUN/report.json`, with the episode traces in `RUN/traces/<method>-seed<S>.jsonl`.
//!
//! `--env libero:ADDR` evaluates on a remote scene (real LIBERO-Object through the bridge: the pick-place
//! protocol and the same held-out item cycle) and `--generalist smolvla:ADDR` routes a remote SmolVLA. A remote
//! generalist carries no trained RL-token encoder or specialists of this run, so with it only the methods that
//! need neither are available (`vla@K`, `oracle-self-route`; z_t is then the mean prefix token, which nothing
//! reads). Its late or failed calls are runtime faults, recorded in the trace.

use crate::pipeline::components::{Protocol, build, held_out_episodes};
use crate::pipeline::evaluate::{Components, evaluate, evaluate_parallel};
use crate::pipeline::method::Method;
use crate::pipeline::report::{MethodReport, Report, method_report};
use crate::usage_bail;
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

/// Arguments of `routerlt eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Run directory holding the trained stages.
    #[arg(long)]
    pub run: PathBuf,
    /// Method (vla@K, oracle-self-route, oracle-rlt, routerlt, routerlt-relabel, routerlt-image-only,
    /// full-trajectory-rl).
    #[arg(long)]
    pub method: String,
    /// Embedded task.
    #[arg(long, default_value = "pick-place")]
    pub task: String,
    /// Held-out episodes.
    #[arg(long, default_value_t = 60)]
    pub episodes: usize,
    /// Seed of the first held-out episode (episode i uses SEED + i).
    #[arg(long, default_value_t = 1_000_000_000_000)]
    pub episode_seed: u64,
    /// Training seed of the stack in RUN (recorded in the report).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Cable-insertion protocol: operator-aligned | autonomous.
    #[arg(long)]
    pub protocol: Option<String>,
    /// Start every episode from a standardized phase-entry state (isolated evaluation; router bypassed).
    #[arg(long)]
    pub entry_state: Option<String>,
    /// With `--entry-state pickup` on pick-place: the recorded entries (`RUN/entries-pickup.json`, written by
    /// `routerlt collect entries`) that isolated episode j starts from (offset j mod n from its item).
    #[arg(long)]
    pub entry_offsets: Option<PathBuf>,
    /// Camera size of the embedded env.
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
    /// Evaluation threads on the embedded env (0 = one per core). The results do not depend on it, bitwise.
    #[arg(long, default_value_t = 0)]
    pub workers: usize,
}

/// The command line of `routerlt eval`: the embedded-benchmark arguments plus the bridge's.
#[derive(clap::Args, Debug, Clone)]
pub struct CliArgs {
    #[command(flatten)]
    pub base: Args,
    #[command(flatten)]
    pub remote: RemoteArgs,
}

/// Evaluating on a remote env and/or with a remote generalist through the bridge.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct RemoteArgs {
    /// Evaluate on a remote env instead: `libero:HOST:PORT` (`libero:` = the loopback default).
    #[arg(long)]
    pub env: Option<String>,
    /// Route a remote generalist instead of RUN's: `smolvla:HOST:PORT` (`smolvla:` = the loopback default).
    #[arg(long)]
    pub generalist: Option<String>,
    /// Deadline of one remote generalist call in milliseconds (0 = 10 s); a later answer is a fault.
    #[arg(long, default_value_t = 10_000)]
    pub generalist_deadline_ms: u64,
}

/// Components of `method` around a remote generalist: the constant or privileged selector with a
/// reference-replaying bank (the methods that need no trained component of the run).
fn remote_components(
    method: Method,
    spec: &routerlt_core::EnvSpec,
    proto: &Protocol,
    generalist: routerlt_bridge::RemoteGeneralist,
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
        latent_dim: routerlt_core::Generalist::spec(&generalist).latent_dim,
        eta: routerlt_core::StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: m,
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        hold_action: None,
    };
    let specialists = (0..m)
        .map(|_| Box::new(ReferenceSpecialist { chunk_len: proto.c_spec }) as Box<dyn routerlt_core::Specialist>)
        .collect();
    Ok((Components { generalist: Box::new(generalist), specialists, selector }, cfg))
}

/// Connect to `--generalist smolvla:ADDR` and check it fits the env.
fn connect_generalist(
    endpoint: &str,
    deadline_ms: u64,
    spec: &routerlt_core::EnvSpec,
) -> anyhow::Result<routerlt_bridge::RemoteGeneralist> {
    let addr = match routerlt_bridge::parse_endpoint(endpoint, "smolvla") {
        Ok(a) => a,
        Err(e) => usage_bail!("--generalist: {e}"),
    };
    let mut cfg = routerlt_bridge::ClientConfig::generalist(&addr);
    cfg.call_timeout = std::time::Duration::from_millis(if deadline_ms == 0 { 10_000 } else { deadline_ms });
    let what = cfg.addr.clone();
    // The prefix width is only known after the handshake: connect with a placeholder, then attach the encoder.
    let g = routerlt_bridge::RemoteGeneralist::connect(cfg, Box::new(routerlt_bridge::MeanPool { dim: 0 }))
        .with_context(|| format!("connecting to the generalist server at {what}"))?;
    routerlt_bridge::check_compatible(g.remote_spec(), spec)?;
    let dim = g.remote_spec().prefix_dim as usize;
    Ok(g.with_encoder(Box::new(routerlt_bridge::MeanPool { dim })))
}

/// Evaluate a method on the held-out episodes (traces go to `RUN/traces/`); returns its report entry.
pub fn evaluate_method(args: &Args) -> anyhow::Result<MethodReport> {
    evaluate_method_on(args, &RemoteArgs::default())
}

/// [`evaluate_method`] on the embedded env or, per `remote`, on a remote env and/or with a remote generalist.
pub fn evaluate_method_on(args: &Args, remote: &RemoteArgs) -> anyhow::Result<MethodReport> {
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
    if remote.env.is_none()
        && let Some(r) = read_report(&args.run.join("report.json")).ok().flatten()
        && r.task != args.task
    {
        usage_bail!(
            "--task {}: {} holds results of {}; evaluate that task, or use another run directory",
            args.task,
            args.run.join("report.json").display(),
            r.task
        );
    }
    let sim = routerlt_sim::SimConfig { image_size: args.image_size, ..Default::default() };
    let make_embedded = || match routerlt_sim::make_env(&args.task, &sim) {
        Ok(e) => Ok(e),
        Err(e) => usage_bail!("--task: {e}"),
    };
    // A remote scene is one connection: it is evaluated on this thread, with the components built here.
    let remote_env: Option<Box<dyn routerlt_core::Env>> = match &remote.env {
        Some(endpoint) => Some(Box::new(super::demos::connect_remote_env(endpoint)?)),
        None => None,
    };
    let spec = match &remote_env {
        Some(e) => e.spec().clone(),
        None => make_embedded()?.spec().clone(),
    };
    // LIBERO-Object is the pick-place analogue: same protocol, same held-out item cycle.
    let task = if remote.env.is_some() { "pick-place" } else { args.task.as_str() };
    let report_task = if remote.env.is_some() { spec.name.as_str() } else { args.task.as_str() };
    let proto = Protocol::for_task(task, spec.control_hz);
    // A remote generalist is one connection too, so its components are built here.
    let remote_comps = match &remote.generalist {
        Some(endpoint) => {
            let g = connect_generalist(endpoint, remote.generalist_deadline_ms, &spec)?;
            Some(remote_components(method, &spec, &proto, g)?)
        }
        None => None,
    };
    let local = || build(method, &args.run, task, &spec, &proto);
    // The runtime configuration; building it here also fails early, on this thread, when a stage is missing.
    let rt_cfg = match &remote_comps {
        Some((_, cfg)) => cfg.clone(),
        None => local()?.1,
    };
    let mut episodes = held_out_episodes(task, args.episodes, args.episode_seed, args.protocol.as_deref());
    let entries = match &args.entry_offsets {
        Some(p) if args.entry_state.is_none() => usage_bail!("--entry-offsets {} needs --entry-state", p.display()),
        Some(p) => Some(crate::pipeline::entries::EntryStates::read(p)?),
        None => None,
    };
    if let (Some(e), Some(s)) = (&entries, &args.entry_state)
        && (e.phase != *s || e.task != task)
    {
        usage_bail!("--entry-offsets were recorded for {} / {}, not {task} / {s}", e.task, e.phase);
    }
    for (j, (_, o)) in episodes.iter_mut().enumerate() {
        o.entry_state.clone_from(&args.entry_state);
        if let Some(e) = &entries {
            e.apply(j, o);
        }
    }
    let traces = args.run.join("traces");
    std::fs::create_dir_all(&traces)?;
    let suffix = args.entry_state.as_deref().map(|e| format!("-entry-{e}")).unwrap_or_default();
    let trace_path = traces.join(format!("{method}{suffix}-seed{}.jsonl", args.seed));
    let mut trace = std::io::BufWriter::new(
        std::fs::File::create(&trace_path).with_context(|| format!("creating {}", trace_path.display()))?,
    );
    let pb = ProgressBar::new(episodes.len() as u64).with_style(
        ProgressStyle::with_template("{prefix:>24} [{bar:30}] {pos}/{len} episodes {elapsed}")
            .unwrap()
            .progress_chars("=> "),
    );
    pb.set_prefix(format!("{method}{suffix}"));
    let eval = match (remote_env, remote_comps) {
        (None, None) => {
            let make = || -> anyhow::Result<(Box<dyn routerlt_core::Env>, Components)> {
                Ok((make_embedded()?, local()?.0))
            };
            evaluate_parallel(&make, &rt_cfg, &episodes, Some(&mut trace), &pb, args.workers)?
        }
        (env, comps) => {
            let mut env = match env {
                Some(e) => e,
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
    let name = format!("{method}{suffix}");
    Ok(method_report(report_task, &name, args.seed, &spec.critical_phases, &eval, proto.tolerance))
}

/// Read-modify-write `report.json` atomically (created for `task` if missing).
pub fn update_report(path: &Path, task: &str, f: impl FnOnce(&mut Report)) -> anyhow::Result<()> {
    let mut r = read_report(path)?.unwrap_or_else(|| Report { task: task.into(), ..Default::default() });
    f(&mut r);
    routerlt_data::atomic::write_atomic(path, serde_json::to_string_pretty(&r)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Put `entry` into the report at `path`, replacing an earlier entry of the same method and seed.
pub fn merge_entry(path: &Path, task: &str, entry: MethodReport, isolated: bool) -> anyhow::Result<()> {
    update_report(path, task, |r| {
        let list = if isolated { &mut r.isolated } else { &mut r.methods };
        list.retain(|x| !(x.method == entry.method && x.seed == entry.seed));
        list.push(entry);
    })
}

/// Read `report.json` if it exists.
pub fn read_report(path: &Path) -> anyhow::Result<Option<Report>> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(Some(serde_json::from_str(&t).with_context(|| format!("parsing {}", path.display()))?)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Run the command (embedded or remote).
pub fn run_cli(cli: CliArgs) -> anyhow::Result<()> {
    let (args, remote) = (&cli.base, &cli.remote);
    let report = args.run.join("report.json");
    let r = evaluate_method_on(args, remote)?;
    // A remote scene's report is keyed by where it ran (the env endpoint), not by an embedded task name.
    let task = remote.env.clone().unwrap_or_else(|| args.task.clone());
    merge_entry(&report, &task, r.clone(), args.entry_state.is_some())?;
    println!(
        "{}: success {}/{} ({:.1} %), stages {:?}, {:.2} successes / 1k steps, provenance {} episodes, {} violations",
        r.method,
        r.successes,
        r.episodes,
        100.0 * r.rates["success"],
        r.stage_successes,
        r.rates["successes_per_1000"],
        r.provenance.episodes_checked,
        r.provenance.violations
    );
    println!("report: {}", report.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use routerlt_bridge::{ServeOptions, pb, serve_env, serve_generalist};
    use routerlt_core::{
        ActionChunk, ControllerError, Encoding, Generalist, GeneralistSpec, Observation, PrefixTokens,
    };

    /// A generalist that always proposes "close the gripper and hold still".
    struct Still;

    impl Generalist for Still {
        fn spec(&self) -> GeneralistSpec {
            GeneralistSpec { horizon: 10, action_dim: 7, latent_dim: 4 }
        }
        fn encode(&mut self, _o: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
            out.prefix = PrefixTokens { len: 2, dim: 4, data: vec![0.5; 8] };
            Ok(())
        }
        fn propose(
            &mut self,
            _o: &Observation,
            _e: &Encoding,
            out: &mut ActionChunk,
        ) -> Result<(), ControllerError> {
            *out = ActionChunk::repeat(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], 10);
            Ok(())
        }
    }

    /// One held-out pick-place episode of VLA@10 at 16 px into `run`, on every core.
    fn vla10_args(run: &Path) -> Args {
        Args {
            run: run.to_path_buf(),
            method: "vla@10".into(),
            task: "pick-place".into(),
            episodes: 1,
            episode_seed: 1_000_000_000_000,
            seed: 0,
            protocol: None,
            entry_state: None,
            entry_offsets: None,
            image_size: 16,
            workers: 0,
        }
    }

    #[test]
    fn nonsense_evaluations_are_refused_before_any_file_is_touched() {
        let run = tempfile::tempdir().unwrap();
        let base = Args { episodes: 0, workers: 1, ..vla10_args(run.path()) };
        let usage = |a: &Args| {
            let e = evaluate_method(a).unwrap_err();
            assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
            e.to_string()
        };
        assert!(usage(&base).contains("--episodes 0"));
        assert!(usage(&Args { episodes: 2, episode_seed: u64::MAX, ..base.clone() }).contains("overflow"));
        // A pick-place run's report refuses a cable evaluation instead of mixing the two.
        update_report(&run.path().join("report.json"), "pick-place", |_| {}).unwrap();
        let e = usage(&Args { episodes: 2, task: "cable-insertion".into(), ..base.clone() });
        assert!(e.contains("holds results of pick-place"), "{e}");
        assert!(std::fs::read_dir(run.path()).unwrap().count() == 1, "nothing but the report we wrote");
    }

    #[test]
    fn eval_against_a_remote_env_and_generalist_writes_report_and_traces() {
        let sim = routerlt_sim::SimConfig { image_size: 16, ..Default::default() };
        let env = serve_env(routerlt_sim::make_env("pick-place", &sim).unwrap(), &ServeOptions::default()).unwrap();
        let cams =
            ["agentview", "wrist"].map(|n| pb::CameraSpec { name: n.into(), width: 16, height: 16 }).to_vec();
        let spec = pb::GeneralistSpec {
            name: "still".into(),
            horizon: 10,
            action_dim: 7,
            prefix_dim: 4,
            max_prefix_len: 8,
            cameras: cams,
            state_dim: 8,
        };
        let g = serve_generalist(Box::new(Still), spec, &ServeOptions::default()).unwrap();
        let run = tempfile::tempdir().unwrap();
        let args = Args { task: "ignored".into(), ..vla10_args(run.path()) };
        let remote = RemoteArgs {
            env: Some(format!("libero:{}", env.addr())),
            generalist: Some(format!("smolvla:{}", g.addr())),
            generalist_deadline_ms: 5_000,
        };
        run_cli(CliArgs { base: args.clone(), remote: remote.clone() }).unwrap();
        let report = read_report(&run.path().join("report.json")).unwrap().unwrap();
        assert_eq!(report.methods.len(), 1);
        let m = &report.methods[0];
        assert_eq!((m.method.as_str(), m.episodes, m.provenance.violations), ("vla@10", 1, 0));
        assert!(m.total_steps > 0);
        let trace = std::fs::read_to_string(run.path().join("traces/vla@10-seed0.jsonl")).unwrap();
        assert_eq!(trace.lines().count() as u64, m.total_steps);
        // Learned methods need components trained on the remote prefix: refused with a usage error.
        let e = evaluate_method_on(&Args { method: "routerlt".into(), ..args }, &remote).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
    }
}
