//! Fuzzing the trace reader (`EpisodeTrace::read_jsonl`, what `analyze`, `audit` and the report read) on stable
//! Rust: valid trace lines mutated structurally (a JSON value replaced by an edge value, removed, duplicated) and
//! byte by byte (flips, insertions, deletions, invalid UTF-8). Every input must give `Ok` or an `Err` naming its
//! line, never a panic. Case counts are in the test names; proptest reports (and shrinks) any input that panics.

use proptest::prelude::*;
use routerlt_core::{ControllerId, EpisodeTrace, PosteriorRecord, TraceRecord};
use routerlt_fuzz::{Op3, anywhere, mutate_bytes, mutate_value};
use serde_json::Value;

/// A clean two-episode trace: the VLA's plan, a switch to π_1, a multi posterior, a fallback, faults.
fn valid_trace() -> String {
    let rec = |episode: u64, t: u64, owner: u8, plan: u64, created: u64| TraceRecord {
        episode,
        t,
        controller: ControllerId(owner),
        phase: if owner == 0 { "PRE".into() } else { "ACTIVE".into() },
        p: if episode == 0 { PosteriorRecord::Binary(0.25) } else { PosteriorRecord::Multi(vec![0.5, 0.25, 0.25]) },
        decision: t.is_multiple_of(2),
        plan_id: plan,
        plan_controller: ControllerId(owner),
        plan_created_at: created,
        action_index: (t - created) as u32,
        fallback: t == 4,
        action: vec![0.1, -0.2, 1.0],
        reward: 0.0,
        done: t == 4,
        privileged_phase: Some("pickup".into()),
        faults: if t == 1 { vec!["clamped".into()] } else { Vec::new() },
    };
    let trace = EpisodeTrace {
        records: vec![
            rec(0, 0, 0, 0, 0),
            rec(0, 1, 0, 0, 0),
            rec(0, 2, 1, 1, 2),
            rec(1, 0, 0, 0, 0),
            rec(1, 4, 1, 1, 4),
        ],
    };
    let mut buf = Vec::new();
    trace.write_jsonl(&mut buf).unwrap();
    String::from_utf8(buf).unwrap()
}

/// Edge values a JSON value is replaced by.
fn edge_values() -> Vec<Value> {
    let mut v: Vec<Value> = serde_json::from_str(
        r#"[null, true, false, 0, -1, 1, 255, 256, -129, 4294967295, 4294967296, 18446744073709551615,
            -9223372036854775808, 9007199254740993, 0.5, -0.0, 1e39, -1e39, 1e-45, 3.4028235e38,
            "", "PRE", "ACTIVE", "POST", "x", "\u0000", "\ud7ff", [], [[]], [1e39], {}, {"p": 1}]"#,
    )
    .unwrap();
    v.push(Value::String("é".repeat(300)));
    v.push(Value::Array(vec![Value::from(0.5); 1000]));
    v
}

fn read(text: &[u8]) -> Result<EpisodeTrace, routerlt_core::TraceError> {
    EpisodeTrace::read_jsonl(&mut &text[..])
}

#[test]
fn the_unmutated_trace_reads_back() {
    let t = read(valid_trace().as_bytes()).unwrap();
    assert_eq!(t.records.len(), 5);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    /// 512 cases: one to four structural mutations of one or two lines; an error names a line.
    #[test]
    fn fuzz_trace_structural_mutations_never_panic_512_cases(
        edits in prop::collection::vec((0usize..5, any::<usize>(), any::<u8>(), any::<usize>()), 1..5),
    ) {
        let mut lines: Vec<Value> =
            valid_trace().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        for (line, target, op, pick) in edits {
            mutate_value(&mut lines[line], target, op, pick, &edge_values(), Op3::Scale(&[-1.0, 1e6, 1e-6, 0.5]));
        }
        let text: String = lines.iter().map(|v| format!("{v}\n")).collect();
        if let Err(e) = read(text.as_bytes()) {
            prop_assert!(e.line >= 1 && e.to_string().starts_with("line "), "{e}");
        }
    }

    /// 512 cases: one to six byte edits anywhere in the file (invalid UTF-8 and broken lines included).
    #[test]
    fn fuzz_trace_byte_mutations_never_panic_512_cases(
        edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..7),
    ) {
        let mut bytes = valid_trace().into_bytes();
        mutate_bytes(&mut bytes, &edits, anywhere, &[]);
        if let Err(e) = read(&bytes) {
            prop_assert!(e.line >= 1 && e.to_string().starts_with("line "), "{e}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// 256 cases: arbitrary bytes and arbitrary JSON-ish text.
    #[test]
    fn fuzz_trace_random_input_never_panics_256_cases(
        bytes in prop::collection::vec(any::<u8>(), 0..400),
        text in "[{}\\[\\]\":,0-9a-z_. \\-e\n]{0,300}",
    ) {
        let _ = read(&bytes);
        let _ = read(text.as_bytes());
    }
}

/// `EpisodeTrace::verify_provenance` (what `routerlt audit` runs on a trace it reads) on two lines of one plan
/// whose first has `"action_index": 4294967295` reports a violation instead of overflowing `+ 1`.
#[test]
fn verify_provenance_on_a_trace_with_u32_max_action_index_does_not_panic() {
    let mut lines: Vec<Value> = valid_trace().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    lines[0]["action_index"] = Value::from(u32::MAX);
    let text: String = lines.iter().map(|v| format!("{v}\n")).collect();
    let trace = read(text.as_bytes()).unwrap();
    let rep = trace.verify_provenance();
    assert!(!rep.violations.is_empty());
}
