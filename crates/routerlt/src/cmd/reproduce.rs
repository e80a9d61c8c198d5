//! `routerlt reproduce`: the flags of the end-to-end run; the pipeline itself is [`routerlt::pipeline::reproduce`].

use routerlt::pipeline::profile::Profile;
use routerlt::pipeline::reproduce::ReproduceStage;
use std::path::PathBuf;

/// Arguments of `routerlt reproduce`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// pick-place | cable-insertion.
    #[arg(long, default_value = "pick-place")]
    pub task: routerlt_sim::Task,
    /// Training seeds (0 … N−1).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Budget profile: tiny | demo | default, or the path of a profile JSON file (start from the output of
    /// `--print-profile`).
    #[arg(long, default_value = "default")]
    pub profile: String,
    /// Print the profile NAME (or the checked profile FILE) as JSON and exit, without running anything: edit a
    /// copy and pass it to --profile. The other flags' overrides (--episodes, --grad-shards, --no-ablations) are
    /// not applied to what is printed.
    #[arg(long, value_name = "NAME|FILE")]
    pub print_profile: Option<String>,
    /// Run directory (default runs/<task>-<name>, the profile's name).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Held-out evaluation episodes (overrides the profile).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Cable-insertion protocols to evaluate (default both).
    #[arg(long)]
    pub protocol: Vec<String>,
    /// Train and evaluate only this training seed (of 0 … seeds−1), so that seeds can run as separate processes
    /// on separate cores; the report still aggregates every seed that has results.
    #[arg(long)]
    pub only_seed: Option<u64>,
    /// Gradient shards per step of the generalist and the encoder, one thread each (overrides the profile).
    /// Faster on several cores; the trained weights, and so the tables, depend on the count.
    #[arg(long)]
    pub grad_shards: Option<usize>,
    /// Skip Table II's ablation rows (the image-only encoder, specialist and router; the full-trajectory
    /// specialist): their stages are not run and their rows are not evaluated.
    #[arg(long)]
    pub no_ablations: bool,
}

impl From<Args> for ReproduceStage {
    fn from(a: Args) -> Self {
        Self {
            task: a.task,
            seeds: a.seeds,
            profile: a.profile,
            run: a.run,
            episodes: a.episodes,
            protocol: a.protocol,
            only_seed: a.only_seed,
            grad_shards: a.grad_shards,
            no_ablations: a.no_ablations,
        }
    }
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(spec) = &args.print_profile {
        match Profile::resolve(spec) {
            Ok(p) => println!("{}", p.to_json()),
            Err(e) => routerlt::usage_bail!("--print-profile {spec}: {e}"),
        }
        return Ok(());
    }
    routerlt::pipeline::reproduce::run(&args.into())
}
