//! `routerlt analyze --traces …`: routing analysis from episode traces (paper §V "Routing analysis").
//!
//! Reads JSON-lines episode traces (DESIGN §5), maps each step's privileged phase through g (the critical phases
//! in specialist order) and reports entry recall strict and with tolerance k, median entry delay,
//! switches/episode, false entries strict and near-boundary, and the episodes whose critical phase never
//! completes — as a table on stdout and as JSON.

use anyhow::Context;
use routerlt::pipeline::evaluate::read_trace;
use routerlt_learn::router::{analyze_routing, episodes_from_trace};
use std::path::{Path, PathBuf};

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Episode trace files (JSON lines, one record per executed step).
    #[arg(long, num_args = 1.., required = true)]
    pub traces: Vec<PathBuf>,
    /// Critical phase names in specialist order (π_1 first); repeat or comma-separate. Default: `pickup`
    /// (pick-place); cable-insertion is `--critical pickup,insertion`.
    #[arg(long, value_delimiter = ',', default_value = "pickup")]
    pub critical: Vec<String>,
    /// Near-boundary tolerance k in control steps (the strict numbers, k = 0, are always reported too).
    #[arg(long, default_value_t = 2)]
    pub tolerance: usize,
    /// Where to write the JSON (default: routing_analysis.json beside the first trace).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace an existing routing analysis at the output path (anything else there is refused, with or without it).
    #[arg(long)]
    pub force: bool,
}

/// Whether `analyze` may write `out` (see [`super::check_file_out`]): a routing analysis it wrote before.
fn check_out(out: &Path, force: bool) -> anyhow::Result<()> {
    super::check_file_out(out, force, "a routing analysis", |b| {
        serde_json::from_slice::<serde_json::Value>(b)
            .is_ok_and(|v| v.get("episodes_without_phase_labels").is_some())
    })
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let out = args.out.clone().unwrap_or_else(|| {
        args.traces
            .first()
            .and_then(|t| t.parent())
            .map(|p| p.join("routing_analysis.json"))
            .unwrap_or_else(|| "routing_analysis.json".into())
    });
    // Before any work, and again just before the write.
    check_out(&out, args.force)?;
    let mut episodes = Vec::new();
    for path in &args.traces {
        let trace = read_trace(path)?;
        match episodes_from_trace(&trace.records, &path.display().to_string()) {
            Ok(eps) => episodes.extend(eps),
            Err(e) => routerlt::usage_bail!("{e}"),
        }
    }
    if episodes.is_empty() {
        routerlt::usage_bail!("the traces hold no executed step");
    }
    let critical: Vec<String> =
        args.critical.iter().map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
    let analysis = match analyze_routing(&episodes, &critical, args.tolerance) {
        Ok(a) => a,
        Err(e) => routerlt::usage_bail!("{e}"),
    };
    if analysis.episodes_without_phase_labels == analysis.episodes {
        eprintln!("warning: no trace step carries a privileged_phase: there are no target intervals to score");
    }
    print!("{}", analysis.table());
    let json = serde_json::to_vec_pretty(&analysis)?;
    check_out(&out, args.force)?;
    routerlt_data::write_atomic(&out, &json).with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {}", out.display());
    Ok(())
}
