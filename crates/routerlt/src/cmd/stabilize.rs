//! `routerlt stabilize --params ETA.json`: replay logged router posteriors through a stabilizer η.
//!
//! Reads JSON lines `{"p": 0.73}` (binary) or `{"p": [p_vla, p_1, …]}` (multi) from stdin, one per decision,
//! and writes `{"decision": i, "phase": "PRE"|"ACTIVE"|"POST", "controller": k}` per line (DESIGN §5). The first
//! line fixes the bank size; every later line must match it. Every value must be a probability in [0, 1] and a
//! multi posterior must sum to 1 ± [`SUM_TOLERANCE`]; ETA.json holds exactly the five fields of η. Bad input exits
//! with code 2, names the file or the line and echoes the value as it was written (`1e39`, not `-inf`).

use anyhow::Context;
use routerlt::usage_bail;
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

/// How far a multi posterior's sum may be from 1.
pub const SUM_TOLERANCE: f64 = 1e-3;

/// Parse η from a file, naming the file and the field on error.
pub fn read_params(path: &std::path::Path) -> anyhow::Result<StabilizerParams> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) => usage_bail!("cannot read {}: {e}", path.display()),
    };
    parse_params(&text, path)
}

/// η from the text of ETA.json (`path` names it in errors): exactly the five fields (an unknown one is an error
/// naming it), thresholds checked as the user wrote them — `"tau_enter": 1e39` is reported as `1e39`, not as the
/// `inf` it would become as an f32.
fn parse_params(text: &str, path: &std::path::Path) -> anyhow::Result<StabilizerParams> {
    let eta: StabilizerParams = match serde_json::from_str(text) {
        Ok(p) => p,
        Err(e) => usage_bail!("{}: {e}", path.display()),
    };
    // It parsed as η, so it is a JSON object holding the two thresholds as numbers.
    let raw: serde_json::Value = serde_json::from_str(text)?;
    for name in ["tau_enter", "tau_exit"] {
        let value = &raw[name];
        if !value.as_f64().is_some_and(|v| (0.0..=1.0).contains(&v)) {
            // Integers as JSON writes them (`-2`), other numbers in Rust's shortest form (`1e39`, not `1e+39`).
            let written = match value.as_f64() {
                Some(v) if !value.is_i64() && !value.is_u64() => format!("{v:?}"),
                _ => value.to_string(),
            };
            usage_bail!("{}: {name} = {written} must be a probability in [0, 1]", path.display());
        }
    }
    if let Err(e) = eta.validate() {
        usage_bail!("{}: {e}", path.display());
    }
    Ok(eta)
}

/// `x` with at most 6 decimals, trailing zeros dropped (`2.7`, not `2.7000000000000006`).
fn short(x: f64) -> String {
    let s = format!("{x:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.to_string() }
}

/// At most 200 characters of a line, for echoing it in an error.
fn excerpt(line: &str) -> String {
    let t = line.trim();
    match t.char_indices().nth(200) {
        Some((i, _)) => format!("{}…", &t[..i]),
        None => t.to_string(),
    }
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
        let line = match line {
            Ok(l) => l,
            Err(e) if e.kind() == std::io::ErrorKind::InvalidData => usage_bail!("line {n}: {e}"),
            Err(e) => return Err(e).with_context(|| format!("reading line {n}")),
        };
        if line.trim().is_empty() {
            continue;
        }
        let parsed: Line = match serde_json::from_str(&line) {
            Ok(l) => l,
            Err(e) => usage_bail!("line {n}: expected {{\"p\": number}} or {{\"p\": [numbers]}}: {e}"),
        };
        // Checked as written (f64), before the f32 conversion that turns 1e39 into inf.
        post.clear();
        match parsed.p {
            P::Binary(p) => {
                if !(0.0..=1.0).contains(&p) {
                    usage_bail!(
                        "line {n}: p = {p:?} is not a probability in [0, 1] (the line reads {})",
                        excerpt(&line)
                    );
                }
                post.extend([1.0 - p as f32, p as f32]);
            }
            P::Multi(v) => {
                if v.len() < 2 {
                    usage_bail!("line {n}: a posterior needs at least two controllers (VLA and one specialist)");
                }
                if let Some((k, x)) = v.iter().enumerate().find(|(_, x)| !(0.0..=1.0).contains(*x)) {
                    usage_bail!(
                        "line {n}: posterior value {k} = {x:?} is not a probability in [0, 1] (the line reads {})",
                        excerpt(&line)
                    );
                }
                let sum: f64 = v.iter().sum();
                if (sum - 1.0).abs() > SUM_TOLERANCE {
                    usage_bail!(
                        "line {n}: the posterior {v:?} sums to {}, not 1 (± {SUM_TOLERANCE}); the line reads {}",
                        short(sum),
                        excerpt(&line)
                    );
                }
                post.extend(v.iter().map(|&x| x as f32));
            }
        }
        if stab.is_none() {
            match Stabilizer::new(eta, post.len() - 1) {
                Ok(s) => stab = Some(s),
                // η was validated, so this is the bank size the line's posterior implies.
                Err(e) => usage_bail!("line {n}: a posterior of {} values: {e}", post.len()),
            }
        }
        let s = stab.as_mut().expect("set above");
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
    use proptest::prelude::*;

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

    fn usage_error(input: &str) -> String {
        let e = go(input).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e}");
        e.to_string()
    }

    #[test]
    fn a_multi_posterior_that_does_not_sum_to_one_is_refused_echoing_the_line() {
        let e = usage_error("{\"p\": [0.2, 0.2, 0.6]}\n{\"p\":[0.9,0.9,0.9]}\n");
        assert!(e.starts_with("line 2: the posterior [0.9, 0.9, 0.9] sums to 2.7, not 1 (± 0.001)"), "{e}");
        assert!(e.contains(r#"the line reads {"p":[0.9,0.9,0.9]}"#), "{e}");
        let e = usage_error("{\"p\": [0.3, 0.3, 0.3]}\n");
        assert!(e.contains("sums to 0.9"), "{e}");
        // Within ± 1e-3 of 1 is a posterior (rounded logs); just outside is not.
        assert_eq!(go("{\"p\": [0.3333, 0.3333, 0.3333]}\n").unwrap().len(), 1);
        assert_eq!(go("{\"p\": [0.5, 0.5009]}\n").unwrap().len(), 1);
        assert!(usage_error("{\"p\": [0.5, 0.502]}\n").contains("sums to 1.002"));
    }

    #[test]
    fn an_out_of_range_value_is_echoed_as_written_not_as_inf() {
        let e = usage_error("{\"p\":1e39}\n");
        assert!(e.starts_with("line 1: p = 1e39 is not a probability in [0, 1]"), "{e}");
        assert!(!e.contains("inf"), "{e}");
        let e = usage_error("{\"p\": 0.5}\n{\"p\": [0.5, -1e39]}\n");
        assert!(e.starts_with("line 2: posterior value 1 = -1e39 is not a probability"), "{e}");
        assert!(!e.contains("inf"), "{e}");
        let e = usage_error("{\"p\": 1e400}\n");
        assert!(e.starts_with("line 1:") && e.contains("out of range"), "{e}");
        // A line that is not UTF-8 is bad input too (exit code 2), naming the line.
        let mut out = Vec::new();
        let e = replay(eta(), &mut &b"{\"p\": 0.5}\n{\"p\": \xff}\n"[..], &mut out).unwrap_err();
        assert!(
            e.downcast_ref::<crate::cmd::UsageError>().is_some() && e.to_string().starts_with("line 2:"),
            "{e}"
        );
    }

    #[test]
    fn eta_json_refuses_unknown_fields_and_echoes_thresholds_as_written() {
        let path = std::path::Path::new("ETA.json");
        let ok = r#"{"tau_enter":0.7,"tau_exit":0.3,"d_enter":2,"d_exit":1,"d_occ":0}"#;
        assert_eq!(parse_params(ok, path).unwrap(), eta());
        let extra = r#"{"tau_enter":0.7,"tau_exit":0.3,"d_enter":2,"d_exit":1,"d_occ":0,"d_occupancy":3}"#;
        let e = parse_params(extra, path).unwrap_err();
        assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some());
        assert!(e.to_string().starts_with("ETA.json: unknown field `d_occupancy`"), "{e}");
        let huge = r#"{"tau_enter":1e39,"tau_exit":0.3,"d_enter":2,"d_exit":1,"d_occ":0}"#;
        let e = parse_params(huge, path).unwrap_err().to_string();
        assert_eq!(e, "ETA.json: tau_enter = 1e39 must be a probability in [0, 1]");
        let e = parse_params(&ok.replace("0.3", "-2"), path).unwrap_err().to_string();
        assert_eq!(e, "ETA.json: tau_exit = -2 must be a probability in [0, 1]");
        let e = parse_params(&ok.replace("\"d_enter\":2", "\"d_enter\":0"), path).unwrap_err().to_string();
        assert!(e.contains("d_enter must be at least 1"), "{e}");
    }

    /// Structural and byte mutations for the fuzz tests below (JSON pointers, edge values).
    mod mutate {
        use serde_json::Value;

        pub fn edge_values() -> Vec<Value> {
            let mut v: Vec<Value> = serde_json::from_str(
                r#"[null, true, false, 0, -1, 1, 2, 0.5, 0.999, 1.0005, -0.0, 4294967295, 4294967296,
                    18446744073709551615, -9223372036854775808, 1e39, -1e39, 1e-45, "", "x", "NaN", [], [0.5],
                    [0.5, 0.5], [0.2, 0.3, 0.5], [1e39, 0], [0.9, 0.9, 0.9], {}, {"p": 0.5}]"#,
            )
            .unwrap();
            v.push(Value::Array(vec![Value::from(0.001); 1000]));
            v
        }

        /// [`routerlt_fuzz::mutate_value`] with these edge values; op 3 scales a number.
        pub fn value(v: &mut Value, target: usize, op: u8, pick: usize) {
            let edges = edge_values();
            routerlt_fuzz::mutate_value(
                v,
                target,
                op,
                pick,
                &edges,
                routerlt_fuzz::Op3::Scale(&[-1.0, 1e6, 1e-6, 1.0005]),
            );
        }

        /// [`routerlt_fuzz::mutate_bytes`] anywhere in the input, without edge words.
        pub fn bytes(bytes: &mut Vec<u8>, edits: &[(usize, u8, u8)]) {
            routerlt_fuzz::mutate_bytes(bytes, edits, routerlt_fuzz::anywhere, &[]);
        }
    }

    /// Replay `input` through `eta`: it succeeds, or fails with a usage error (exit code 2) naming a line.
    fn replay_is_ok_or_names_a_line(eta: StabilizerParams, input: &[u8]) -> Result<(), String> {
        let mut out = Vec::new();
        match replay(eta, &mut &input[..], &mut out) {
            Ok(()) => Ok(()),
            Err(e)
                if e.downcast_ref::<crate::cmd::UsageError>().is_some() && e.to_string().starts_with("line ") =>
            {
                Ok(())
            }
            Err(e) => Err(format!("not a usage error naming a line: {e:#}")),
        }
    }

    /// One to six lines `{"p": …}` holding a number, a list or junk from a JSON-ish alphabet (a regex).
    const RANDOM_LINES: &str = concat!(
        "(\\{\"p\": ?(-?[0-9.e+]{1,8}|\\[(-?[0-9.e]{1,6}, ?){0,4}[0-9.e]{0,6}\\]|[a-z\"{}]{0,4})",
        "\\}\n){1,6}"
    );
    const VALID_LINES: &str = "{\"p\": 0.9}\n{\"p\": 0.8}\n{\"p\": 0.1}\n";
    const VALID_MULTI: &str = "{\"p\": [0.1, 0.1, 0.8]}\n{\"p\": [0.2, 0.7, 0.1]}\n{\"p\": [0.9, 0.05, 0.05]}\n";

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

        /// 512 cases: one to four structural mutations of valid binary or multi lines.
        #[test]
        fn fuzz_stabilize_mutated_lines_never_panic_512_cases(
            multi in any::<bool>(),
            edits in prop::collection::vec((0usize..3, any::<usize>(), 0u8..4, any::<usize>()), 1..5),
        ) {
            let text = if multi { VALID_MULTI } else { VALID_LINES };
            let mut lines: Vec<serde_json::Value> =
                text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
            for (line, target, op, pick) in edits {
                mutate::value(&mut lines[line], target, op, pick);
            }
            let input: String = lines.iter().map(|v| format!("{v}\n")).collect();
            prop_assert_eq!(replay_is_ok_or_names_a_line(eta(), input.as_bytes()), Ok(()));
        }

        /// 512 cases: one to six byte edits of valid lines (broken JSON, invalid UTF-8, split and joined lines).
        #[test]
        fn fuzz_stabilize_byte_mutated_lines_never_panic_512_cases(
            multi in any::<bool>(),
            edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..7),
        ) {
            let mut bytes = (if multi { VALID_MULTI } else { VALID_LINES }).as_bytes().to_vec();
            mutate::bytes(&mut bytes, &edits);
            prop_assert_eq!(replay_is_ok_or_names_a_line(eta(), &bytes), Ok(()));
        }

        /// 512 cases: random lines from a JSON-ish alphabet, and random bytes.
        #[test]
        fn fuzz_stabilize_random_lines_never_panic_512_cases(
            text in RANDOM_LINES,
            bytes in prop::collection::vec(any::<u8>(), 0..200),
        ) {
            prop_assert_eq!(replay_is_ok_or_names_a_line(eta(), text.as_bytes()), Ok(()));
            prop_assert_eq!(replay_is_ok_or_names_a_line(eta(), &bytes), Ok(()));
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        /// 256 cases: ETA.json mutated (structurally, then byte by byte) and read from a file as the command does.
        /// An accepted η then replays valid lines.
        #[test]
        fn fuzz_eta_json_never_panics_256_cases(
            structural in prop::collection::vec((any::<usize>(), 0u8..4, any::<usize>()), 0..4),
            edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 0..4),
        ) {
            let mut v =
                serde_json::json!({"tau_enter": 0.7, "tau_exit": 0.3, "d_enter": 2, "d_exit": 1, "d_occ": 0});
            for (target, op, pick) in structural {
                mutate::value(&mut v, target, op, pick);
            }
            let mut bytes = v.to_string().into_bytes();
            mutate::bytes(&mut bytes, &edits);
            let d = tempfile::tempdir().unwrap();
            let path = d.path().join("eta.json");
            std::fs::write(&path, &bytes).unwrap();
            match read_params(&path) {
                Ok(eta) => {
                    prop_assert!(eta.validate().is_ok());
                    prop_assert_eq!(replay_is_ok_or_names_a_line(eta, VALID_MULTI.as_bytes()), Ok(()));
                }
                Err(e) => {
                    prop_assert!(e.downcast_ref::<crate::cmd::UsageError>().is_some(), "{e:#}");
                    prop_assert!(e.to_string().contains("eta.json"), "{e:#}");
                }
            }
        }

        /// 256 cases: report.json (`eval::read_report`, what `eval`, `demo` and `reproduce` read back) mutated
        /// structurally and byte by byte. The reader lives in eval.rs / report.rs; its fuzzing sits here with the
        /// other readers of user-edited files in this crate.
        #[test]
        fn fuzz_report_json_reading_never_panics_256_cases(
            structural in prop::collection::vec((any::<usize>(), 0u8..4, any::<usize>()), 0..5),
            edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 0..4),
        ) {
            use routerlt::pipeline::report::{MethodReport, Report, Skipped};
            let entry = MethodReport {
                method: "routerlt".into(),
                episodes: 2,
                successes: 1,
                stage_successes: [("pickup".to_string(), 2)].into(),
                rates: [("success".to_string(), 0.5)].into(),
                wilson95: [("success".to_string(), [0.1, 0.9])].into(),
                episode_seeds: vec![1_000_000_000_000, 1_000_000_000_001],
                faults: [("clamped".to_string(), 3)].into(),
                ..Default::default()
            };
            let report = Report {
                task: "pick-place".into(),
                profile: "tiny".into(),
                methods: vec![entry.clone()],
                isolated: vec![entry],
                skipped: vec![Skipped {
                    method: "routerlt-image-only".into(),
                    seed: 0,
                    reason: "no labels".into(),
                }],
                ..Default::default()
            };
            let mut v = serde_json::to_value(&report).unwrap();
            for (target, op, pick) in structural {
                mutate::value(&mut v, target, op, pick);
            }
            let mut bytes = v.to_string().into_bytes();
            mutate::bytes(&mut bytes, &edits);
            let d = tempfile::tempdir().unwrap();
            let path = d.path().join("report.json");
            std::fs::write(&path, &bytes).unwrap();
            if let Err(e) = routerlt::pipeline::eval::read_report(&path) {
                prop_assert!(format!("{e:#}").contains("report.json"), "{e:#}");
            }
        }
    }
}
