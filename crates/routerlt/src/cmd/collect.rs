//! `routerlt collect …`: the flags of the collection stages; the stages themselves are
//! [`routerlt::pipeline::collect`].

use routerlt::pipeline::collect::{self, EntriesStage, RoutingStage};
use std::path::PathBuf;

/// Collection commands.
#[derive(clap::Subcommand, Debug)]
pub enum Cmd {
    /// Rollouts under privileged routing with frozen specialists: z_t, controller labels, privileged phases.
    Routing(RoutingArgs),
    /// Where the run's generalist (VLA@10) enters a phase on training seeds: the entry states of isolated
    /// evaluations (`RUN/entries-<phase>.json`).
    Entries(EntriesArgs),
}

/// Arguments of `collect entries`.
#[derive(clap::Args, Debug)]
pub struct EntriesArgs {
    /// Run directory (reads RUN/vla, RUN/encoder; writes RUN/entries-<phase>.json).
    #[arg(long)]
    pub run: PathBuf,
    /// Embedded manipulation task (pick-place, cable-insertion; the connector is cable's item).
    #[arg(long, default_value = "pick-place")]
    pub task: routerlt_sim::Task,
    /// The phase whose entries are recorded.
    #[arg(long, default_value = "pickup")]
    pub phase: String,
    /// Episodes run (those that never enter the phase add no entry).
    #[arg(long, value_parser = super::bounded::<u32>(1, 100_000), default_value_t = 60)]
    pub episodes: u32,
    /// Stop once this many entries are recorded (`--episodes` is then the most run).
    #[arg(long, value_parser = super::bounded::<u32>(1, 100_000))]
    pub entries: Option<u32>,
    /// Camera size of the embedded env (the evaluation's).
    #[arg(long, value_parser = super::bounded::<u32>(8, super::MAX_IMAGE_SIZE), default_value_t = 64)]
    pub image_size: u32,
    /// Reset option `protocol` of the recorded episodes (cable-insertion: operator-aligned | autonomous; default:
    /// the env's). Each entry keeps it, so its replay runs under the same protocol.
    #[arg(long)]
    pub protocol: Option<String>,
    /// Output file (default RUN/entries-<phase>.json).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace an existing entries file at the output path (anything else there is refused, with or without it).
    #[arg(long)]
    pub force: bool,
}

impl From<EntriesArgs> for EntriesStage {
    fn from(a: EntriesArgs) -> Self {
        Self {
            run: a.run,
            task: a.task,
            phase: a.phase,
            episodes: a.episodes,
            entries: a.entries,
            image_size: a.image_size,
            protocol: a.protocol,
            out: a.out,
            force: a.force,
        }
    }
}

/// Arguments of `collect routing`.
#[derive(clap::Args, Debug)]
pub struct RoutingArgs {
    /// Run directory (reads RUN/vla, RUN/encoder, RUN/specialist-*; writes RUN/routing).
    #[arg(long)]
    pub run: PathBuf,
    /// Episodes to collect (train + validation).
    #[arg(long, value_parser = super::bounded::<usize>(1, 100_000))]
    pub episodes: usize,
    /// Embedded env.
    #[arg(long, default_value = "pick-place")]
    pub env: routerlt_sim::Task,
    /// Task variants taken in turn, episode by episode (e.g. pick-place objects, `--task "tomato sauce,butter"`);
    /// default: the env's own choice per seed.
    #[arg(long, value_delimiter = ',')]
    pub task: Vec<String>,
    /// Episode i is reset with seed SEED + i.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Fraction of episodes kept for validation (a contiguous tail of seeds).
    #[arg(long, default_value_t = 0.2)]
    pub val_fraction: f64,
    /// Δ_r: router query interval in control steps.
    #[arg(long, default_value_t = 5)]
    pub delta_r: usize,
    /// C_VLA: actions executed per generalist proposal.
    #[arg(long, default_value_t = 10)]
    pub c_vla: usize,
    /// C: specialist chunk length (and reference length).
    #[arg(long, default_value_t = 10)]
    pub c_spec: usize,
    /// Use the generalist's own reference as every "specialist" (oracle self-route) instead of loading
    /// RUN/specialist-*: collects the same labels without trained specialists.
    #[arg(long)]
    pub self_route: bool,
    /// Camera size of the embedded env.
    #[arg(long, value_parser = super::bounded::<u32>(8, super::MAX_IMAGE_SIZE), default_value_t = 64)]
    pub image_size: u32,
    /// With `--entry-every K`: every K-th episode starts from this phase's standardized entry state (reset option
    /// `entry_state`) — for a generalist that never reaches the critical phase on its own, e.g. the tiny CI
    /// profile's, so the labels still hold decisions of its specialist.
    #[arg(long, requires = "entry_every")]
    pub entry_state: Option<String>,
    /// K of `--entry-state` (episode i starts from the entry when i mod K = K − 1; 1: every episode).
    #[arg(long, default_value_t = 0, requires = "entry_state")]
    pub entry_every: usize,
    /// Collect from a remote env instead of the embedded --env: `libero:HOST:PORT`, several endpoints
    /// `libero:H1:P1,H2:P2` or `libero:@FILE` (one HOST:PORT a line), one worker per endpoint. Its cameras are the
    /// server's.
    #[arg(long, conflicts_with = "env")]
    pub remote_env: Option<String>,
    /// The token and TLS trust of the env servers (with --remote-env).
    #[command(flatten)]
    pub auth: super::remote::BridgeAuthArgs,
    /// Whether `--image-size` was given on the command line (with --remote-env, a size the server does not render
    /// is refused rather than ignored).
    #[arg(skip)]
    pub image_size_given: bool,
}

impl From<RoutingArgs> for RoutingStage {
    fn from(a: RoutingArgs) -> Self {
        Self {
            run: a.run,
            episodes: a.episodes,
            env: a.env,
            task: a.task,
            seed: a.seed,
            val_fraction: a.val_fraction,
            delta_r: a.delta_r,
            c_vla: a.c_vla,
            c_spec: a.c_spec,
            self_route: a.self_route,
            image_size: a.image_size,
            entry_state: a.entry_state,
            entry_every: a.entry_every,
        }
    }
}

/// Run the command.
pub fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Routing(a) => routing(a),
        Cmd::Entries(a) => collect::entries(&a.into()),
    }
}

/// `collect routing`: on the embedded `--env`, or with `--remote-env` on every endpoint it lists.
///
/// A separate flag rather than `--env libero:…` (eval's and demos' form): here `--env` is the embedded task, a
/// typed `routerlt_sim::Task` in the stage configuration that `reproduce` builds too, and a remote env replaces it
/// rather than being one of its values.
pub fn routing(a: RoutingArgs) -> anyhow::Result<()> {
    routing_stats(a).map(drop)
}

/// [`routing`], returning the episodes retried on another endpoint and the endpoints lost (none without
/// `--remote-env`).
fn routing_stats(a: RoutingArgs) -> anyhow::Result<routerlt_core::SpreadStats> {
    let (remote, auth, size_given, size) = (a.remote_env.clone(), a.auth.clone(), a.image_size_given, a.image_size);
    let stage = RoutingStage::from(a);
    let Some(endpoint) = remote else { return collect::routing(&stage).map(|()| Default::default()) };
    let list = super::remote::flag_endpoints("--remote-env", &endpoint)?;
    let envs = super::remote::connect_envs(&list, &auth)?;
    if size_given {
        super::remote::check_image_size(size, routerlt_core::Env::spec(&envs[0]), "--remote-env", &endpoint)?;
    }
    let envs = envs.into_iter().map(|e| Box::new(e) as Box<dyn routerlt_core::Env + Send>).collect();
    collect::routing_remote(&stage, envs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cmd::eval::tests::{dying_server, pick_place16};
    use crate::cmd::train_vla::tests::{copy_dir, run_dir, snapshot};
    use routerlt_bridge::{ServeOptions, serve_env};
    use std::path::Path;

    /// A run directory of its own holding the shared test run's generalist (routing writes RUN/routing).
    fn run_with_generalist(root: &Path) -> PathBuf {
        let run = root.join("run");
        for d in ["vla", "encoder"] {
            copy_dir(&run_dir().join(d), &run.join(d));
        }
        run
    }

    /// `collect routing --self-route --remote-env libero:ADDRS` of 3 episodes, the last starting from the pickup
    /// entry: the routing dataset's files.
    fn over_endpoints(
        root: &Path,
        addrs: &[String],
    ) -> anyhow::Result<(std::collections::BTreeMap<PathBuf, Vec<u8>>, routerlt_core::SpreadStats)> {
        let run = run_with_generalist(root);
        let stats = routing_stats(RoutingArgs {
            run: run.clone(),
            episodes: 3,
            env: routerlt_sim::Task::PickPlace,
            task: Vec::new(),
            seed: 1000,
            val_fraction: 0.34,
            delta_r: 5,
            c_vla: 10,
            c_spec: 10,
            self_route: true,
            image_size: 16,
            entry_state: Some("pickup".into()),
            entry_every: 3,
            remote_env: Some(format!("libero:{}", addrs.join(","))),
            auth: Default::default(),
            image_size_given: true,
        })?;
        Ok((snapshot(&run.join("routing")), stats))
    }

    #[test]
    fn routing_over_two_endpoints_writes_the_files_of_one_and_survives_a_killed_endpoint() {
        let serve = || serve_env(pick_place16(), &ServeOptions::default()).unwrap();
        let (a, b) = (serve(), serve());
        let d = tempfile::tempdir().unwrap();
        let (one, stats) = over_endpoints(&d.path().join("one"), &[a.addr().to_string()]).unwrap();
        assert!(one.values().any(|b| !b.is_empty()), "{:?}", one.keys());
        assert_eq!(stats, Default::default());
        let (two, stats) =
            over_endpoints(&d.path().join("two"), &[a.addr().to_string(), b.addr().to_string()]).unwrap();
        assert!(two == one, "two endpoints wrote another routing dataset than one");
        assert_eq!(stats.retries, 0);
        // The first endpoint dies at step 20 of its first episode: the episode restarts on the second endpoint.
        let (dying, killer) = dying_server(20);
        let (survived, stats) = over_endpoints(&d.path().join("survived"), &[dying, b.addr().to_string()]).unwrap();
        killer.join().unwrap();
        assert!(survived == one, "a retried episode changed the routing dataset");
        assert_eq!((stats.retries, stats.lost_endpoints.len()), (1, 1), "{:?}", stats.lost_endpoints);
    }

    #[test]
    fn a_bad_remote_env_is_a_usage_error_naming_the_flag() {
        let d = tempfile::tempdir().unwrap();
        let e = routing_stats(RoutingArgs {
            run: d.path().to_path_buf(),
            episodes: 2,
            env: routerlt_sim::Task::PickPlace,
            task: Vec::new(),
            seed: 0,
            val_fraction: 0.5,
            delta_r: 5,
            c_vla: 10,
            c_spec: 10,
            self_route: true,
            image_size: 16,
            entry_state: None,
            entry_every: 0,
            remote_env: Some("libero:127.0.0.1:1,127.0.0.1:1".into()),
            auth: Default::default(),
            image_size_given: false,
        })
        .unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
        assert!(e.to_string().starts_with("--remote-env: endpoint 127.0.0.1:1 is listed twice"), "{e}");
    }
}
