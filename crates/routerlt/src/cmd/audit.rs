//! `routerlt audit --traces …`: the provenance audit from trace files alone (DESIGN §5).
//!
//! Every executed action must come from the plan of the controller that owned that step, issued at or after that
//! controller took control, with the plan's actions executed consecutively from its first. The rules are
//! [`routerlt_core::EpisodeTrace::verify_provenance`]'s, the same function whose counts `report.json`'s `provenance` blocks hold;
//! this command applies them to any trace (one written by another runtime, a bridge run, or an edited file).
//! Exit status 0 when clean, 1 when a violation is found (each is printed), 2 on unreadable input.

use std::path::PathBuf;

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Episode trace files (JSON lines, one record per executed step).
    #[arg(long, num_args = 1.., required = true)]
    pub traces: Vec<PathBuf>,
    /// Print at most this many violations per file (all are counted).
    #[arg(long, default_value_t = 20)]
    pub show: usize,
}

/// The audit of one file.
#[derive(Debug)]
pub struct FileAudit {
    /// The file.
    pub path: PathBuf,
    /// Its provenance report.
    pub report: routerlt_core::ProvenanceReport,
}

/// Audit every file; unreadable input is a usage error naming the file and line.
pub fn audit(paths: &[PathBuf]) -> anyhow::Result<Vec<FileAudit>> {
    let mut out = Vec::new();
    for path in paths {
        let trace = routerlt::pipeline::evaluate::read_trace(path)?;
        if trace.records.is_empty() {
            // A wrong path to an empty file must not pass as a clean audit.
            routerlt::usage_bail!("{}: the trace holds no executed step", path.display());
        }
        out.push(FileAudit { path: path.clone(), report: trace.verify_provenance() });
    }
    Ok(out)
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let audits = audit(&args.traces)?;
    let mut violations = 0usize;
    for a in &audits {
        let r = &a.report;
        println!(
            "{}: {} episodes, {} steps, {} violations",
            a.path.display(),
            r.episodes_checked,
            r.steps_checked,
            r.violations.len()
        );
        for v in r.violations.iter().take(args.show) {
            println!("  {v}");
        }
        if r.violations.len() > args.show {
            println!("  … {} more", r.violations.len() - args.show);
        }
        violations += r.violations.len();
    }
    if violations > 0 {
        anyhow::bail!("provenance audit failed: {violations} violation(s) in {} file(s)", audits.len());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(t: u64, owner: u8, plan: u64, plan_ctrl: u8, created: u64) -> String {
        format!(
            r#"{{"episode":0,"t":{t},"controller":{owner},"phase":"PRE","p":0.0,"decision":false,"plan_id":{plan},"plan_controller":{plan_ctrl},"plan_created_at":{created},"action_index":{},"action":[0.0],"reward":0.0,"done":false}}"#,
            t - created
        )
    }

    #[test]
    fn a_trace_file_with_a_stale_action_fails_the_audit_and_bad_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let clean = dir.path().join("clean.jsonl");
        std::fs::write(&clean, [line(0, 0, 0, 0, 0), line(1, 1, 1, 1, 1), line(2, 1, 1, 1, 1)].join("\n")).unwrap();
        let a = audit(std::slice::from_ref(&clean)).unwrap();
        assert_eq!((a[0].report.steps_checked, a[0].report.violations.len()), (3, 0));
        run(Args { traces: vec![clean.clone()], show: 5 }).unwrap();
        // t 1: π_1 took control but the VLA's plan 0 goes on.
        let dirty = dir.path().join("dirty.jsonl");
        std::fs::write(&dirty, [line(0, 0, 0, 0, 0), line(1, 1, 0, 0, 0)].join("\n")).unwrap();
        let err = run(Args { traces: vec![clean, dirty.clone()], show: 5 }).unwrap_err().to_string();
        assert!(err.contains("provenance audit failed: 1 violation(s) in 2 file(s)"), "{err}");
        std::fs::write(&dirty, "").unwrap();
        let err = format!("{:#}", audit(std::slice::from_ref(&dirty)).unwrap_err());
        assert!(err.contains("holds no executed step"), "{err}");
        std::fs::write(&dirty, "{not json").unwrap();
        let err = format!("{:#}", audit(std::slice::from_ref(&dirty)).unwrap_err());
        assert!(err.contains("dirty.jsonl: line 1"), "{err}");
        let err = format!("{:#}", audit(&[dir.path().join("missing.jsonl")]).unwrap_err());
        assert!(err.contains("cannot open trace") && err.contains("missing.jsonl"), "{err}");
    }
}
