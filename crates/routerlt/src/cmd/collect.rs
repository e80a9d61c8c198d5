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
    /// Embedded task (pick-place).
    #[arg(long, default_value = "pick-place")]
    pub task: routerlt_sim::Task,
    /// The phase whose entries are recorded.
    #[arg(long, default_value = "pickup")]
    pub phase: String,
    /// Episodes run (those that never enter the phase add no entry).
    #[arg(long, value_parser = super::bounded::<u32>(1, 100_000), default_value_t = 60)]
    pub episodes: u32,
    /// Camera size of the embedded env (the evaluation's).
    #[arg(long, value_parser = super::bounded::<u32>(8, super::MAX_IMAGE_SIZE), default_value_t = 64)]
    pub image_size: u32,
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
            image_size: a.image_size,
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
        Cmd::Routing(a) => collect::routing(&a.into()),
        Cmd::Entries(a) => collect::entries(&a.into()),
    }
}
