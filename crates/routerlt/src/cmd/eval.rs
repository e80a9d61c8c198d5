//! `routerlt eval --run RUN --method M`: evaluate a method on the held-out episodes of a task and append its
//! entry to `RUN/report.json`, with the episode traces in `RUN/traces/<method>-seed<S>.jsonl`.

use crate::pipeline::components::{Protocol, build, held_out_episodes};
use crate::pipeline::evaluate::evaluate;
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
    /// Method (vla@K, oracle-self-route, oracle-rlt, routerlt, routerlt-image-only, full-trajectory-rl).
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
    /// Camera size of the embedded env.
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
}

/// Evaluate a method on the held-out episodes (traces go to `RUN/traces/`); returns its report entry.
pub fn evaluate_method(args: &Args) -> anyhow::Result<MethodReport> {
    let method: Method = match args.method.parse() {
        Ok(m) => m,
        Err(e) => usage_bail!("--method: {e}"),
    };
    let cfg = routerlt_sim::SimConfig { image_size: args.image_size, ..Default::default() };
    let mut env = match routerlt_sim::make_env(&args.task, &cfg) {
        Ok(e) => e,
        Err(e) => usage_bail!("--task: {e}"),
    };
    let spec = env.spec().clone();
    let proto = Protocol::for_task(&args.task, spec.control_hz);
    let (mut comps, rt_cfg) = build(method, &args.run, &args.task, &spec, &proto)?;
    let mut episodes = held_out_episodes(&args.task, args.episodes, args.episode_seed, args.protocol.as_deref());
    for (_, o) in &mut episodes {
        o.entry_state.clone_from(&args.entry_state);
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
    let eval = evaluate(env.as_mut(), &mut comps, &rt_cfg, &episodes, Some(&mut trace), &pb)?;
    pb.finish();
    let name = format!("{method}{suffix}");
    Ok(method_report(&args.task, &name, args.seed, &spec.critical_phases, &eval, proto.tolerance))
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

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let report = args.run.join("report.json");
    let r = evaluate_method(&args)?;
    merge_entry(&report, &args.task, r.clone(), args.entry_state.is_some())?;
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
