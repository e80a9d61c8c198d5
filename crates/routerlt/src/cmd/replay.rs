//! `routerlt replay`: replay a JSON-lines action sequence in an env.
//!
//! Each input line is either a JSON array of action components (`[0.1, -0.3, …]`) or an object with an `"action"`
//! array (so an episode trace's lines replay directly). One JSON line per executed step goes to stdout:
//! `{"t", "reward", "terminated", "truncated", "phase"}` plus `"state"` where the env exposes one (pendulum:
//! `[th, thdot]`).

use anyhow::Context;
use routerlt_core::ResetOptions;
use routerlt_sim::{SimConfig, Task};
use std::io::{BufRead, BufReader, Write};

/// Arguments of this command.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Env name (pick-place, cable-insertion, pendulum).
    #[arg(long)]
    pub env: Task,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Exact initial state, comma-separated (pendulum: th,thdot).
    #[arg(long)]
    pub init_state: Option<String>,
    /// JSON-lines action file, or `-` for stdin.
    #[arg(long)]
    pub actions: String,
    /// Reset options.
    #[command(flatten)]
    pub reset: super::env::ResetArgs,
    /// Render the cameras while replaying (slower; off by default since the output has no images).
    #[arg(long)]
    pub render: bool,
}

/// Parse `--init-state v1,v2,…`.
fn parse_state(s: &str) -> anyhow::Result<Vec<f64>> {
    let mut out = Vec::new();
    for (i, part) in s.split(',').enumerate() {
        let v: f64 = match part.trim().parse() {
            Ok(v) => v,
            Err(_) => routerlt::usage_bail!("--init-state: value {} ({part:?}) is not a number", i + 1),
        };
        if !v.is_finite() {
            routerlt::usage_bail!("--init-state: value {} ({part:?}) is not finite", i + 1);
        }
        out.push(v);
    }
    Ok(out)
}

/// Parse one action line: `[..]` or `{"action": [..]}`.
fn parse_action(line: &str) -> Result<Vec<f32>, String> {
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| format!("not JSON: {e}"))?;
    let arr = match &v {
        serde_json::Value::Array(a) => a,
        serde_json::Value::Object(o) => match o.get("action") {
            Some(serde_json::Value::Array(a)) => a,
            _ => return Err("object without an \"action\" array".into()),
        },
        _ => return Err("expected an array or an object with \"action\"".into()),
    };
    arr.iter()
        .enumerate()
        .map(|(i, x)| x.as_f64().map(|f| f as f32).ok_or_else(|| format!("component {i} is not a number")))
        .collect()
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let init_state = args.init_state.as_deref().map(parse_state).transpose()?;
    let cfg = SimConfig { render: args.render, ..Default::default() };
    let mut env = args.env.make_env(&cfg)?;
    let opts = ResetOptions { init_state, ..args.reset.options() };
    if let Err(e) = env.reset(args.seed, &opts) {
        routerlt::usage_bail!("reset of {} failed: {e}", args.env);
    }
    let (name, reader): (String, Box<dyn BufRead>) = if args.actions == "-" {
        ("<stdin>".into(), Box::new(BufReader::new(std::io::stdin())))
    } else {
        let f =
            std::fs::File::open(&args.actions).with_context(|| format!("opening --actions {}", args.actions))?;
        (args.actions.clone(), Box::new(BufReader::new(f)))
    };
    let phases = env.spec().phase_names.clone();
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut ended_at: Option<usize> = None;
    let mut ignored = 0usize;
    for (i, line) in reader.lines().enumerate() {
        let line = line.with_context(|| format!("reading {name}"))?;
        if line.trim().is_empty() {
            continue;
        }
        if ended_at.is_some() {
            ignored += 1;
            continue;
        }
        let action = match parse_action(&line) {
            Ok(a) => a,
            Err(e) => routerlt::usage_bail!("{name}:{}: {e}", i + 1),
        };
        let step = match env.step(&action) {
            Ok(s) => s,
            Err(e) => routerlt::usage_bail!("{name}:{}: {e}", i + 1),
        };
        let phase = step.info.privileged_phase.and_then(|p| phases.get(p as usize).cloned());
        let mut rec = serde_json::json!({
            "t": step.observation.t,
            "reward": step.reward,
            "terminated": step.terminated,
            "truncated": step.truncated,
            "phase": phase,
        });
        if let Some(state) = &step.info.state {
            rec["state"] = serde_json::json!(state);
        }
        if step.info.action_clamped {
            rec["action_clamped"] = serde_json::json!(true);
        }
        writeln!(out, "{rec}")?;
        if step.terminated || step.truncated {
            ended_at = Some(i + 1);
        }
    }
    if let (Some(line), true) = (ended_at, ignored > 0) {
        eprintln!("warning: the episode ended at {name}:{line}; {ignored} further action line(s) ignored");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_arrays_and_trace_objects() {
        assert_eq!(parse_action("[0.5, -1]").unwrap(), vec![0.5, -1.0]);
        assert_eq!(parse_action(r#"{"t": 3, "action": [1.5]}"#).unwrap(), vec![1.5]);
        assert!(parse_action("[1, \"x\"]").unwrap_err().contains("component 1"));
        assert!(parse_action("{\"a\": 1}").is_err());
        assert!(parse_action("nope").is_err());
    }

    #[test]
    fn parses_init_state() {
        assert_eq!(parse_state("1.5, -0.25").unwrap(), vec![1.5, -0.25]);
        assert!(parse_state("1,x").is_err());
        assert!(parse_state("inf").is_err());
    }
}
