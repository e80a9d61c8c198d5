//! `routerlt stabilize --params ETA.json`: replay logged router posteriors through a stabilizer η.
//!
//! Reads JSON lines `{"p": 0.73}` (binary) or `{"p": [p_vla, p_1, …]}` (multi) from stdin, one per decision,
//! and writes `{"decision": i, "phase": "PRE"|"ACTIVE"|"POST", "controller": k}` per line (DESIGN §5). The first
//! line fixes the bank size; every later line must match it. Bad input exits with code 2 and names the line.

use crate::usage_bail;
use anyhow::Context;
use routerlt_core::{Stabilizer, StabilizerParams};
use serde::Deserialize;
use std::io::{BufRead, BufWriter, Write};
use std::path::PathBuf;

/// Arguments of `routerlt stabilize`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// η as JSON: {"tau_enter", "tau_exit", "d_enter", "d_exit", "d_occ"}.
    #[arg(long)]
    pub params: PathBuf,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum P {
    Binary(f64),
    Multi(Vec<f64>),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Line {
    p: P,
}

/// Parse η from a file, naming the file and the field on error.
pub fn read_params(path: &std::path::Path) -> anyhow::Result<StabilizerParams> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) => usage_bail!("cannot read {}: {e}", path.display()),
    };
    let eta: StabilizerParams = match serde_json::from_str(&text) {
        Ok(p) => p,
        Err(e) => usage_bail!("{}: {e}", path.display()),
    };
    if let Err(e) = eta.validate() {
        usage_bail!("{}: {e}", path.display());
    }
    Ok(eta)
}

/// Run the command on stdin/stdout.
pub fn run(args: Args) -> anyhow::Result<()> {
    let eta = read_params(&args.params)?;
    let stdin = std::io::stdin();
    let stdout = std::io::stdout();
    replay(eta, &mut stdin.lock(), &mut BufWriter::new(stdout.lock()))
}

/// Replay posteriors from `input` through η, writing decisions to `out`.
pub fn replay(eta: StabilizerParams, input: &mut dyn BufRead, out: &mut dyn Write) -> anyhow::Result<()> {
    let mut stab: Option<Stabilizer> = None;
    let mut post = Vec::new();
    let mut decision = 0u64;
    for (i, line) in input.lines().enumerate() {
        let n = i + 1;
        let line = line.with_context(|| format!("reading line {n}"))?;
        if line.trim().is_empty() {
            continue;
        }
        let parsed: Line = match serde_json::from_str(&line) {
            Ok(l) => l,
            Err(e) => usage_bail!("line {n}: expected {{\"p\": number}} or {{\"p\": [numbers]}}: {e}"),
        };
        post.clear();
        match parsed.p {
            P::Binary(p) => post.extend([1.0 - p as f32, p as f32]),
            P::Multi(v) => post.extend(v.iter().map(|&x| x as f32)),
        }
        if post.len() < 2 {
            usage_bail!("line {n}: a posterior needs at least two controllers (VLA and one specialist)");
        }
        let s = stab.get_or_insert_with(|| Stabilizer::new(eta, post.len() - 1).expect("η validated"));
        if let Err(e) = s.check_posterior(&post) {
            usage_bail!("line {n}: {e}");
        }
        let phase = s.decide(&post);
        writeln!(
            out,
            "{}",
            serde_json::json!({"decision": decision, "phase": phase.as_str(), "controller": phase.controller().0})
        )?;
        decision += 1;
    }
    out.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eta() -> StabilizerParams {
        StabilizerParams { tau_enter: 0.7, tau_exit: 0.3, d_enter: 2, d_exit: 1, d_occ: 0 }
    }

    fn go(input: &str) -> anyhow::Result<Vec<serde_json::Value>> {
        let mut out = Vec::new();
        replay(eta(), &mut input.as_bytes(), &mut out)?;
        Ok(String::from_utf8(out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect())
    }

    #[test]
    fn binary_and_multi() {
        let r = go("{\"p\": 0.9}\n{\"p\": 0.9}\n{\"p\": 0.1}\n").unwrap();
        let phases: Vec<&str> = r.iter().map(|v| v["phase"].as_str().unwrap()).collect();
        assert_eq!(phases, ["PRE", "ACTIVE", "POST"]);
        assert_eq!(r[1]["controller"], 1);
        let r = go("{\"p\": [0.1, 0.1, 0.8]}\n{\"p\": [0.1, 0.1, 0.8]}\n").unwrap();
        assert_eq!(r[1]["controller"], 2);
    }

    #[test]
    fn errors_name_the_line_and_are_usage_errors() {
        for (input, needle) in [
            ("{\"p\": 0.5}\n{\"p\": NaN}\n", "line 2"),
            ("{\"p\": 1.5}\n", "line 1"),
            ("{\"p\": [0.5, 0.5]}\n{\"p\": [0.2, 0.2, 0.6]}\n", "line 2"),
            ("{\"q\": 0.5}\n", "line 1"),
        ] {
            let e = go(input).unwrap_err();
            assert!(e.to_string().contains(needle), "{e}");
            assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some());
        }
    }
}
