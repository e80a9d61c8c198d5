//! `routerlt eval`: the flags of one evaluation and the bridge's, over [`routerlt::pipeline::eval`] (which
//! documents what is evaluated and recorded).
//!
//! `--env libero:ADDR` evaluates on a remote scene (real LIBERO-Object through the bridge: the pick-place
//! protocol and the same held-out item cycle) and `--generalist smolvla:ADDR` routes a remote SmolVLA. A remote
//! generalist carries no trained RL-token encoder or specialists of this run, so with it only the methods that
//! need neither are available (`vla@K`, `oracle-self-route`; z_t is then the mean prefix token, which nothing
//! reads). Its late or failed calls are runtime faults, recorded in the trace.

use anyhow::Context;
use routerlt::pipeline::components::HELD_OUT_SEED_BASE;
use routerlt::pipeline::entries::EntryMode;
use routerlt::pipeline::eval::{self, EvalStage, Evaluated};
use routerlt::usage_bail;
use std::path::PathBuf;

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
    pub task: routerlt_sim::Task,
    /// Held-out episodes.
    #[arg(long, default_value_t = 60)]
    pub episodes: usize,
    /// Seed of the first held-out episode (episode i uses SEED + i).
    #[arg(long, default_value_t = HELD_OUT_SEED_BASE)]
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
    /// `routerlt collect entries`) that isolated episode j starts from, per `--entry-mode`.
    #[arg(long)]
    pub entry_offsets: Option<PathBuf>,
    /// How isolated episode j starts from the recorded entries: `replay` (entry j's own seed: RUN's VLA@10 runs up
    /// to its recorded entry step and hands over the live state; `--episode-seed` is unused) or `offset` (held-out
    /// episode j, arm at rest at the recorded TCP offset and yaw, fingers open). Both give the evaluated
    /// controller the env's full horizon from the entry.
    #[arg(long, value_enum, default_value_t = EntryMode::Replay)]
    pub entry_mode: EntryMode,
    /// Camera size of the embedded env.
    #[arg(long, value_parser = super::bounded::<u32>(8, super::MAX_IMAGE_SIZE), default_value_t = 64)]
    pub image_size: u32,
    /// Evaluation threads on the embedded env (0 = one per core). The results do not depend on it, bitwise.
    #[arg(long, value_parser = super::bounded::<usize>(0, 1024), default_value_t = 0)]
    pub workers: usize,
}

impl From<Args> for EvalStage {
    fn from(a: Args) -> Self {
        Self {
            run: a.run,
            method: a.method,
            task: a.task,
            episodes: a.episodes,
            episode_seed: a.episode_seed,
            seed: a.seed,
            protocol: a.protocol,
            entry_state: a.entry_state,
            entry_offsets: a.entry_offsets,
            entry_mode: a.entry_mode,
            image_size: a.image_size,
            workers: a.workers,
        }
    }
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
    /// The token and TLS trust of the bridge servers (env and generalist).
    #[command(flatten)]
    pub auth: super::remote::BridgeAuthArgs,
    /// Whether `--image-size` was given on the command line (refused when the remote env renders another size).
    #[arg(skip)]
    pub image_size_given: bool,
}

/// Connect to `--generalist smolvla:ADDR` and check it fits the env.
fn connect_generalist(
    endpoint: &str,
    deadline_ms: u64,
    auth: &super::remote::BridgeAuthArgs,
    spec: &routerlt_core::EnvSpec,
) -> anyhow::Result<routerlt_bridge::RemoteGeneralist> {
    let addr = match routerlt_bridge::parse_endpoint(endpoint, "smolvla") {
        Ok(a) => a,
        Err(e) => usage_bail!("--generalist: {e}"),
    };
    let mut cfg = routerlt_bridge::ClientConfig::generalist(&addr);
    cfg.call_timeout = std::time::Duration::from_millis(if deadline_ms == 0 { 10_000 } else { deadline_ms });
    auth.apply(&mut cfg)?;
    let what = cfg.addr.clone();
    // The prefix width is only known after the handshake: connect with a placeholder, then attach the encoder.
    let g = routerlt_bridge::RemoteGeneralist::connect(cfg, Box::new(routerlt_bridge::MeanPool { dim: 0 }))
        .with_context(|| format!("connecting to the generalist server at {what}"))?;
    routerlt_bridge::check_compatible(g.remote_spec(), spec)?;
    let dim = g.remote_spec().prefix_dim as usize;
    Ok(g.with_encoder(Box::new(routerlt_bridge::MeanPool { dim })))
}

/// [`eval::evaluate_method_on`] with the bridge connections `remote` names: one per `--env` endpoint (checked
/// against `--image-size` when it was typed), and the `--generalist`.
pub fn evaluate_method_on(args: &EvalStage, remote: &RemoteArgs) -> anyhow::Result<Evaluated> {
    // Remote scenes: one connection per endpoint, each driven by its own worker (with a remote generalist, the
    // one connection it has, on this thread).
    let envs = match &remote.env {
        Some(endpoint) => {
            let list = super::remote::env_endpoints(endpoint)?;
            if list.len() > 1 && remote.generalist.is_some() {
                usage_bail!(
                    "--env lists {} endpoints, but --generalist is one connection serving one episode at a time; \
                     give one --env endpoint with --generalist",
                    list.len()
                );
            }
            let envs = super::remote::connect_envs(&list, &remote.auth)?;
            if remote.image_size_given {
                super::remote::check_image_size(
                    args.image_size,
                    routerlt_core::Env::spec(&envs[0]),
                    "--env",
                    endpoint,
                )?;
            }
            Some(envs)
        }
        None => None,
    };
    let connect = |spec: &routerlt_core::EnvSpec| -> anyhow::Result<Box<dyn routerlt_core::Generalist>> {
        let endpoint = remote.generalist.as_deref().context("no --generalist")?;
        Ok(Box::new(connect_generalist(endpoint, remote.generalist_deadline_ms, &remote.auth, spec)?))
    };
    let generalist = remote.generalist.is_some().then_some(&connect as &dyn Fn(&routerlt_core::EnvSpec) -> _);
    eval::evaluate_method_on(args, eval::Remote { envs, generalist })
}

/// Run the command (embedded or remote).
pub fn run_cli(cli: CliArgs) -> anyhow::Result<()> {
    run_with(&cli.base.into(), &cli.remote)
}

/// [`run_cli`] on the converted configuration.
fn run_with(args: &EvalStage, remote: &RemoteArgs) -> anyhow::Result<()> {
    let report = args.run.join("report.json");
    let evaluated = evaluate_method_on(args, remote)?;
    // The report's task is the run's (a remote scene runs the pick-place protocol on the run's pick-place
    // stack); each entry says where it ran (`env`).
    let task = if remote.env.is_some() { "pick-place" } else { args.task.name() };
    let r = evaluated.record(&report, task, args.entry_state.is_some())?;
    println!(
        "{} on {}: success {}/{} ({:.1} %), stages {:?}, {:.2} successes / 1k steps, provenance {} episodes, {} violations",
        r.method,
        r.env,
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
pub(crate) mod tests {
    use super::*;
    use indicatif::ProgressBar;
    use routerlt::pipeline::components::{Protocol, held_out_episodes};
    use routerlt::pipeline::entries::EntryStates;
    use routerlt::pipeline::eval::remote_components;
    use routerlt::pipeline::eval::{evaluate_method, read_report, trace_name, update_report};
    use routerlt::pipeline::evaluate::{Components, evaluate_endpoints};
    use routerlt::pipeline::method::Method;
    use routerlt::pipeline::report::{MethodReport, Report};
    use routerlt_bridge::{ServeOptions, pb, serve_env, serve_generalist};
    use routerlt_core::Env as _;
    use routerlt_core::{
        ActionChunk, ControllerError, Encoding, Generalist, GeneralistSpec, Observation, PrefixTokens,
    };
    use std::path::Path;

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
    fn vla10_args(run: &Path) -> EvalStage {
        EvalStage {
            run: run.to_path_buf(),
            method: "vla@10".into(),
            task: routerlt_sim::Task::PickPlace,
            episodes: 1,
            episode_seed: HELD_OUT_SEED_BASE,
            seed: 0,
            protocol: None,
            entry_state: None,
            entry_offsets: None,
            entry_mode: EntryMode::Replay,
            image_size: 16,
            workers: 0,
        }
    }

    #[test]
    fn nonsense_evaluations_are_refused_before_any_file_is_touched() {
        let run = tempfile::tempdir().unwrap();
        let base = EvalStage { episodes: 0, workers: 1, ..vla10_args(run.path()) };
        let usage = |a: &EvalStage| {
            let e = evaluate_method(a).unwrap_err();
            assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
            e.to_string()
        };
        assert!(usage(&base).contains("--episodes 0"));
        assert!(usage(&EvalStage { episodes: 2, episode_seed: u64::MAX, ..base.clone() }).contains("overflow"));
        // A pick-place run's report refuses a cable evaluation instead of mixing the two.
        update_report(&run.path().join("report.json"), "pick-place", |_| {}).unwrap();
        let e = usage(&EvalStage { episodes: 2, task: routerlt_sim::Task::CableInsertion, ..base.clone() });
        assert!(e.contains("holds results of pick-place"), "{e}");
        let names: Vec<_> = std::fs::read_dir(run.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 2, "nothing but the report we wrote and its lock: {names:?}");
    }

    #[test]
    fn replayed_entries_that_cannot_replay_are_refused_naming_the_file_before_any_stage_loads() {
        let run = tempfile::tempdir().unwrap();
        let e = EntryStates {
            source: "vla@10".into(),
            task: "pick-place".into(),
            phase: "pickup".into(),
            first_seed: routerlt::pipeline::entries::ENTRY_SEED_BASE,
            episodes: 1,
            offsets: vec![[0.002, -0.007, 0.057, 0.107]],
            items: vec!["butter".into()],
            seeds: vec![routerlt::pipeline::entries::ENTRY_SEED_BASE],
            steps: vec![13],
            reset_options: vec![routerlt_core::ResetOptions { task: Some("butter".into()), ..Default::default() }],
            image_size: Some(64),
        };
        let path = run.path().join("entries-pickup.json");
        let base = EvalStage {
            entry_state: Some("pickup".into()),
            entry_offsets: Some(path.clone()),
            workers: 1,
            ..vla10_args(run.path())
        };
        let usage = |a: &EvalStage, want: &str| {
            let err = evaluate_method(a).unwrap_err();
            assert!(err.downcast_ref::<crate::cmd::UsageError>().is_some(), "{err}");
            let m = err.to_string();
            assert!(m.contains(&path.display().to_string()) && m.contains(want), "{want}: {m}");
        };
        std::fs::write(&path, serde_json::to_string(&e).unwrap()).unwrap();
        // Recorded at 64 px, evaluated at 16 px; more episodes than entries.
        usage(&base, "recorded at 64 px");
        usage(&EvalStage { image_size: 64, episodes: 2, ..base.clone() }, "1 replayable entries, 2 episodes asked");
        // A file from before replayable entries: refused in replay mode, naming the missing field.
        let old =
            EntryStates { seeds: vec![], steps: vec![], reset_options: vec![], image_size: None, ..e.clone() };
        std::fs::write(&path, serde_json::to_string(&old).unwrap()).unwrap();
        usage(&EvalStage { image_size: 64, ..base.clone() }, "`seeds`");
        // Offset mode takes it (and then fails only for the missing generalist of this empty run).
        let err =
            evaluate_method(&EvalStage { entry_mode: EntryMode::Offset, ..base.clone() }).unwrap_err().to_string();
        assert!(err.contains("loading the generalist"), "{err}");
        // Cable entries replay only: offset mode teleports pick-place's arm.
        let cable = EntryStates {
            task: "cable-insertion".into(),
            items: vec![String::new()],
            reset_options: vec![routerlt_core::ResetOptions::default()],
            ..e
        };
        std::fs::write(&path, serde_json::to_string(&cable).unwrap()).unwrap();
        let on_cable = EvalStage { task: routerlt_sim::Task::CableInsertion, image_size: 64, ..base };
        usage(&EvalStage { entry_mode: EntryMode::Offset, ..on_cable.clone() }, "--entry-mode replay");
        let err = evaluate_method(&on_cable).unwrap_err().to_string();
        assert!(err.contains("loading the generalist"), "replay mode takes cable entries: {err}");
        // Entries recorded under the env's default protocol do not label an autonomous row.
        usage(
            &EvalStage { protocol: Some("autonomous".into()), ..on_cable.clone() },
            "was recorded under protocol (the env's default)",
        );
        assert!(!run.path().join("traces").exists(), "nothing written");
    }

    /// A remote "still" generalist on loopback (the embedded env needs no trained stage with it).
    fn still_server() -> (routerlt_bridge::ServerHandle, RemoteArgs) {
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
        let remote = RemoteArgs {
            env: None,
            generalist: Some(format!("smolvla:{}", g.addr())),
            generalist_deadline_ms: 5_000,
            auth: Default::default(),
            image_size_given: false,
        };
        (g, remote)
    }

    fn trace_lines(run: &Path, method: &str) -> u64 {
        std::fs::read_to_string(run.join(format!("traces/{method}-seed0.jsonl"))).unwrap().lines().count() as u64
    }

    #[test]
    fn concurrent_evaluations_keep_every_entry_and_matching_traces() {
        let (_g, remote) = still_server();
        let run = tempfile::tempdir().unwrap();
        let report = run.path().join("report.json");
        let base = EvalStage { workers: 1, ..vla10_args(run.path()) };
        // Different methods at once: both entries survive. The same method twice with different episode counts:
        // whichever records last owns both the trace and the entry, never a trace of one and an entry of the other.
        let jobs = [("vla@10", 1), ("vla@5", 1), ("vla@10", 2)];
        std::thread::scope(|s| {
            for (m, n) in jobs {
                let (a, remote, report) =
                    (EvalStage { method: m.into(), episodes: n, ..base.clone() }, &remote, &report);
                s.spawn(move || {
                    evaluate_method_on(&a, remote).unwrap().record(report, "pick-place", false).unwrap()
                });
            }
        });
        let r = read_report(&report).unwrap().unwrap();
        let mut names: Vec<_> = r.methods.iter().map(|m| m.method.as_str()).collect();
        names.sort_unstable();
        assert_eq!(names, ["vla@10", "vla@5"]);
        for m in &r.methods {
            assert_eq!(trace_lines(run.path(), &m.method), m.total_steps, "{}", m.method);
        }
        let leftovers: Vec<_> = std::fs::read_dir(run.path().join("traces"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
    }

    #[test]
    fn an_evaluation_that_is_not_recorded_leaves_the_previous_trace_and_entry() {
        let (_g, remote) = still_server();
        let run = tempfile::tempdir().unwrap();
        let report = run.path().join("report.json");
        let a = EvalStage { workers: 1, ..vla10_args(run.path()) };
        let first = evaluate_method_on(&a, &remote).unwrap().record(&report, "pick-place", false).unwrap();
        let (trace, entry) = (trace_lines(run.path(), "vla@10"), read_report(&report).unwrap());
        // A second run that fails (or is killed) after writing its whole trace: nothing it wrote is visible.
        let second = evaluate_method_on(&EvalStage { episodes: 2, ..a.clone() }, &remote).unwrap();
        assert!(second.entry.total_steps > first.total_steps);
        drop(second);
        assert_eq!(trace_lines(run.path(), "vla@10"), trace);
        assert_eq!(read_report(&report).unwrap(), entry);
        assert_eq!(std::fs::read_dir(run.path().join("traces")).unwrap().count(), 1, "no temporary left");
    }

    #[test]
    fn eval_against_a_remote_env_and_generalist_writes_report_and_traces() {
        let sim = routerlt_sim::SimConfig { image_size: 16, ..Default::default() };
        let env = serve_env(routerlt_sim::make_env("pick-place", &sim).unwrap(), &ServeOptions::default()).unwrap();
        let (_g, still) = still_server();
        let run = tempfile::tempdir().unwrap();
        // The task is ignored on a remote env (LIBERO-Object runs the pick-place protocol).
        let args = EvalStage { task: routerlt_sim::Task::CableInsertion, ..vla10_args(run.path()) };
        let remote = RemoteArgs { env: Some(format!("libero:{}", env.addr())), ..still };
        run_with(&args.clone(), &remote.clone()).unwrap();
        let report = read_report(&run.path().join("report.json")).unwrap().unwrap();
        assert_eq!(report.methods.len(), 1);
        let m = &report.methods[0];
        assert_eq!((m.method.as_str(), m.episodes, m.provenance.violations), ("vla@10", 1, 0));
        assert_eq!((report.task.as_str(), m.env.as_str()), ("pick-place", "remote:pick-place"));
        assert!(m.total_steps > 0);
        let trace =
            std::fs::read_to_string(run.path().join("traces/vla@10-seed0.remote-pick-place.jsonl")).unwrap();
        assert_eq!(trace.lines().count() as u64, m.total_steps);
        // Learned methods need components trained on the remote prefix: refused with a usage error.
        let e = evaluate_method_on(&EvalStage { method: "routerlt".into(), ..args }, &remote).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
    }

    #[test]
    fn a_remote_evaluation_never_replaces_the_embedded_entry_or_trace_of_the_same_method() {
        let sim = routerlt_sim::SimConfig { image_size: 16, ..Default::default() };
        let env = serve_env(routerlt_sim::make_env("pick-place", &sim).unwrap(), &ServeOptions::default()).unwrap();
        let (_g, still) = still_server();
        let run = tempfile::tempdir().unwrap();
        let report = run.path().join("report.json");
        let a = EvalStage { workers: 1, ..vla10_args(run.path()) };
        // The embedded entry first (remote generalist, embedded env), then the same method and seed remotely.
        evaluate_method_on(&a, &still).unwrap().record(&report, "pick-place", false).unwrap();
        let embedded_trace = std::fs::read(run.path().join("traces/vla@10-seed0.jsonl")).unwrap();
        let remote = RemoteArgs { env: Some(format!("libero:{}", env.addr())), ..still.clone() };
        for _ in 0..2 {
            run_with(&EvalStage { episodes: 2, ..a.clone() }, &remote.clone()).unwrap();
        }
        let r = read_report(&report).unwrap().unwrap();
        let mut got: Vec<_> = r.methods.iter().map(|m| (m.env.as_str(), m.method.as_str(), m.episodes)).collect();
        got.sort_unstable();
        assert_eq!(got, [("embedded:pick-place", "vla@10", 1), ("remote:pick-place", "vla@10", 2)]);
        assert_eq!(std::fs::read(run.path().join("traces/vla@10-seed0.jsonl")).unwrap(), embedded_trace);
        // The restriction to one env is what the reproduction's tables read.
        assert_eq!(r.of_env("embedded:pick-place").methods.len(), 1);
        assert_eq!(r.other_envs("embedded:pick-place"), ["remote:pick-place"]);
    }

    #[test]
    fn a_report_written_before_entries_had_an_env_reads_as_the_embedded_env_of_its_task() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("report.json");
        let entry = MethodReport { method: "vla@10".into(), episodes: 3, ..Default::default() };
        let mut old = serde_json::to_value(Report {
            task: "cable-insertion".into(),
            methods: vec![entry.clone()],
            isolated: vec![entry],
            ..Default::default()
        })
        .unwrap();
        for list in ["methods", "isolated"] {
            old[list][0].as_object_mut().unwrap().remove("env");
        }
        std::fs::write(&path, serde_json::to_string(&old).unwrap()).unwrap();
        let r = read_report(&path).unwrap().unwrap();
        for m in r.methods.iter().chain(&r.isolated) {
            assert_eq!(m.env, "embedded:cable-insertion");
        }
    }

    #[test]
    fn isolated_modes_and_protocols_get_names_of_their_own() {
        use routerlt::pipeline::eval::entry_suffix;
        // Replayed handovers keep the names every earlier report has; the other modes are rows of their own.
        assert_eq!(entry_suffix(None, None), "");
        assert_eq!(entry_suffix(Some("pickup"), Some("replay")), "-entry-pickup");
        assert_eq!(entry_suffix(Some("insertion"), Some("standardized")), "-entry-insertion-standardized");
        assert_eq!(entry_suffix(Some("pickup"), Some("offset")), "-entry-pickup-offset");
        // Two protocols of one method are two traces; no protocol keeps the name.
        let cable = |p| trace_name("routerlt", p, 1, "embedded:cable-insertion", "cable-insertion");
        assert_eq!(cable(Some("autonomous")), "routerlt@autonomous-seed1.jsonl");
        assert_ne!(cable(Some("autonomous")), cable(Some("operator-aligned")));
        assert_eq!(cable(None), "routerlt-seed1.jsonl");
    }

    #[test]
    fn trace_names_keep_the_embedded_name_and_tag_every_other_env() {
        assert_eq!(trace_name("vla@10", None, 2, "embedded:pick-place", "pick-place"), "vla@10-seed2.jsonl");
        assert_eq!(
            trace_name("vla@10", None, 2, "libero:libero_object", "pick-place"),
            "vla@10-seed2.libero-libero_object.jsonl"
        );
        assert_eq!(trace_name("x", None, 0, "remote:a/../b", "pick-place"), "x-seed0.remote-a-..-b.jsonl");
    }

    /// The embedded pick-place env at 16 px that fails like a killed server once `die_at` steps (over all its
    /// episodes) have run: the flag is raised and that step takes long enough for the test to stop the server
    /// under it. Served with its scripted expert (for `demos`).
    struct DiesAt {
        env: crate::cmd::serve::SimExpert,
        steps: usize,
        die_at: usize,
        dying: std::sync::Arc<std::sync::atomic::AtomicBool>,
    }

    impl routerlt_core::Env for DiesAt {
        fn spec(&self) -> &routerlt_core::EnvSpec {
            self.env.spec()
        }
        fn reset(
            &mut self,
            seed: u64,
            o: &routerlt_core::ResetOptions,
        ) -> Result<(Observation, routerlt_core::StepInfo), routerlt_core::EnvError> {
            self.env.reset(seed, o)
        }
        fn step(&mut self, a: &[f32]) -> Result<routerlt_core::Step, routerlt_core::EnvError> {
            self.steps += 1;
            if self.steps == self.die_at {
                self.dying.store(true, std::sync::atomic::Ordering::SeqCst);
                std::thread::sleep(std::time::Duration::from_millis(300));
            }
            self.env.step(a)
        }
    }

    impl routerlt_bridge::ExpertEnv for DiesAt {
        fn scripted_action(&mut self) -> Option<Vec<f32>> {
            routerlt_bridge::ExpertEnv::scripted_action(&mut self.env)
        }
    }

    /// The embedded pick-place env at 16 px with its scripted expert.
    fn sim16() -> crate::cmd::serve::SimExpert {
        let sim = routerlt_sim::SimConfig { image_size: 16, ..Default::default() };
        crate::cmd::serve::SimExpert(routerlt_sim::make_env("pick-place", &sim).unwrap())
    }

    /// Serve pick-place at 16 px with its scripted expert.
    pub(crate) fn expert_server() -> routerlt_bridge::ServerHandle {
        routerlt_bridge::serve_expert_env(Box::new(sim16()), &ServeOptions::default()).unwrap()
    }

    /// Serve a [`DiesAt`] pick-place that dies at step `die_at`, with the thread that stops its server the moment
    /// it does (join it after the run): the server's address and that thread.
    pub(crate) fn dying_server(die_at: usize) -> (String, std::thread::JoinHandle<()>) {
        let dying = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let env = DiesAt { env: sim16(), steps: 0, die_at, dying: dying.clone() };
        let server = routerlt_bridge::serve_expert_env(Box::new(env), &ServeOptions::default()).unwrap();
        let addr = server.addr().to_string();
        // Bounded: should the other endpoint take every episode before this one steps (a starved scheduler), the
        // server is stopped anyway after two minutes, and the test's retry count fails instead of hanging CI.
        let killer = std::thread::spawn(move || {
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
            while !dying.load(std::sync::atomic::Ordering::SeqCst) && std::time::Instant::now() < deadline {
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
            server.stop();
        });
        (addr, killer)
    }

    pub(crate) fn pick_place16() -> Box<dyn routerlt_core::Env + Send> {
        let sim = routerlt_sim::SimConfig { image_size: 16, ..Default::default() };
        routerlt_sim::make_env("pick-place", &sim).unwrap()
    }

    /// VLA@10 with the "still" generalist over the env endpoints `addrs`: the evaluation and its trace bytes.
    fn over_endpoints(
        addrs: &[String],
        episodes: usize,
    ) -> anyhow::Result<(routerlt::pipeline::evaluate::MethodEval, Vec<u8>)> {
        let envs = super::super::remote::connect_envs(addrs, &Default::default())?;
        let spec = envs[0].spec().clone();
        let proto = Protocol::for_task(routerlt_sim::Task::PickPlace, spec.control_hz);
        let cfg = remote_components(Method::Vla(10), &spec, &proto, Box::new(Still))?.1;
        let eps = held_out_episodes(routerlt_sim::Task::PickPlace, episodes, HELD_OUT_SEED_BASE, None);
        let n = envs.len();
        let slots = std::sync::Mutex::new(envs.into_iter().map(Some).collect::<Vec<_>>());
        let make = |i: usize| -> anyhow::Result<(Box<dyn routerlt_core::Env>, Components)> {
            let env = slots.lock().unwrap()[i].take().unwrap();
            Ok((Box::new(env), remote_components(Method::Vla(10), &spec, &proto, Box::new(Still))?.0))
        };
        let mut trace = Vec::new();
        let e = evaluate_endpoints(&make, n, &cfg, &eps, Some(&mut trace), &ProgressBar::hidden())?;
        Ok((e, trace))
    }

    #[test]
    fn episodes_spread_over_two_endpoints_are_bitwise_those_of_one_and_survive_a_killed_endpoint() {
        let a = serve_env(pick_place16(), &ServeOptions::default()).unwrap();
        let b = serve_env(pick_place16(), &ServeOptions::default()).unwrap();
        let (one, one_trace) = over_endpoints(&[a.addr().to_string()], 4).unwrap();
        let (two, two_trace) = over_endpoints(&[a.addr().to_string(), b.addr().to_string()], 4).unwrap();
        assert_eq!(two.episodes, one.episodes);
        assert_eq!(two_trace, one_trace, "traces differ");
        assert_eq!((one.retries, two.retries), (0, 0));
        // Endpoint c dies in the middle of its first episode (step 20 of ≥ 100): that episode restarts from its reset
        // on d, the run completes on d alone, and the results are still bitwise those of one endpoint.
        let (c, killer) = dying_server(20);
        let d = serve_env(pick_place16(), &ServeOptions::default()).unwrap();
        let addrs = [c, d.addr().to_string()];
        let (survived, survived_trace) = over_endpoints(&addrs, 4).unwrap();
        killer.join().unwrap();
        assert_eq!(survived.episodes, one.episodes);
        assert_eq!(survived_trace, one_trace);
        assert_eq!(survived.retries, 1);
        assert_eq!(survived.lost_endpoints.len(), 1);
        assert!(survived.lost_endpoints[0].contains("endpoint 0") && survived.lost_endpoints[0].contains("lost"));
        // With every endpoint dead the evaluation fails, naming them, instead of hanging or reporting fewer episodes.
        drop(d);
        let e = over_endpoints(&addrs, 2).unwrap_err().to_string();
        assert!(e.contains("no env endpoint answered"), "{e}");
    }

    #[test]
    fn several_env_endpoints_with_one_remote_generalist_are_refused() {
        let (_g, still) = still_server();
        let run = tempfile::tempdir().unwrap();
        let remote = RemoteArgs { env: Some("libero:127.0.0.1:1,127.0.0.1:2".into()), ..still };
        let e = evaluate_method_on(&vla10_args(run.path()), &remote).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
        assert!(e.to_string().contains("--generalist"), "{e}");
    }
}
