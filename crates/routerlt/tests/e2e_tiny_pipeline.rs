//! End to end on the tiny profile: every stage, every method, and the report's invariants.

use std::process::Command;

fn routerlt() -> Command {
    Command::new(env!("CARGO_BIN_EXE_routerlt"))
}

/// `reproduce --task TASK --seeds 1 --profile tiny` into `run`, which must succeed; its combined `report.json`.
fn tiny_reproduction(task: &str, run: &std::path::Path) -> serde_json::Value {
    let out = routerlt()
        .args(["reproduce", "--task", task, "--seeds", "1", "--profile", "tiny", "--run"])
        .arg(run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "reproduce failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(run.join("report.json")).unwrap()).unwrap()
}

#[test]
fn tiny_reproduction_report_is_consistent() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let report = tiny_reproduction("pick-place", &run);
    assert_eq!(report["task"], "pick-place");
    let methods = report["methods"].as_array().unwrap();
    let names: Vec<&str> = methods.iter().map(|m| m["method"].as_str().unwrap()).collect();
    // The tiny profile starts every second routing episode at the pickup entry, so the labels hold π_1 decisions
    // and both learned routers are fitted and evaluated: only an isolated pickup row may be skipped (when the
    // tiny generalist enters pickup in none of the entry episodes), with its reason.
    let skipped: Vec<&str> = report["skipped"]
        .as_array()
        .map(|v| v.iter().map(|s| s["method"].as_str().unwrap()).collect())
        .unwrap_or_default();
    for s in report["skipped"].as_array().into_iter().flatten() {
        let m = s["method"].as_str().unwrap();
        assert!(m.ends_with("-entry-pickup"), "only isolated rows may be skipped: {s}");
        assert!(!s["reason"].as_str().unwrap().is_empty());
    }
    for want in ["routerlt", "routerlt-relabel", "routerlt-image-only"] {
        assert!(names.contains(&want), "the learned router {want} was not evaluated: {names:?} / {skipped:?}");
    }
    for want in [
        "vla@5",
        "vla@10",
        "oracle-self-route",
        "oracle-rlt",
        "routerlt",
        "routerlt-relabel",
        "routerlt-image-only",
        "full-trajectory-rl",
    ] {
        assert!(
            names.contains(&want) || skipped.contains(&want),
            "missing {want} in {names:?} / skipped {skipped:?}"
        );
    }
    let seeds0 = &methods[0]["episode_seeds"];
    for m in methods {
        let episodes = m["episodes"].as_u64().unwrap();
        let successes = m["successes"].as_u64().unwrap();
        assert!(episodes > 0 && successes <= episodes);
        for (_, k) in m["stage_successes"].as_object().unwrap() {
            assert!(k.as_u64().unwrap() <= episodes);
        }
        assert!(m["total_steps"].as_u64().unwrap() >= episodes, "every episode executes at least one step");
        assert_eq!(&m["episode_seeds"], seeds0, "every method saw the same episodes in the same order");
        assert_eq!(m["provenance"]["episodes_checked"].as_u64().unwrap(), episodes);
        assert_eq!(m["provenance"]["violations"].as_u64().unwrap(), 0, "{}", m["method"]);
        let rate = m["rates"]["success"].as_f64().unwrap();
        assert!((rate - successes as f64 / episodes as f64).abs() < 1e-12);
    }
    // The relabel round of the tiny profile: recorded per round in metrics.json and in the union routing set,
    // on relabel seeds (never held-out ones), with every row's source.
    let relabel = run.join("seed0").join("router-relabel");
    let rm: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(relabel.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(rm["relabel_rounds"], 1, "{rm}");
    let rounds = rm["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 2);
    for r in rounds {
        for k in ["val_auprc", "eta", "val", "privileged_val"] {
            assert!(!r[k].is_null(), "round {}: no {k}", r["round"]);
        }
        assert!(r["val"]["false_entries_per_episode"].is_number() && r["val"]["entry_recall"].is_number());
    }
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(relabel.join("routing").join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["format"], "routerlt-routing-jsonl/2");
    let seeds = meta["relabel"][0]["seeds"].as_array().unwrap();
    assert_eq!(seeds.len(), 2);
    assert!(seeds.iter().all(|s| (700_000_000_000..800_000_000_000).contains(&s.as_u64().unwrap())), "{seeds:?}");
    let steps = std::fs::read_to_string(relabel.join("routing").join("steps.jsonl")).unwrap();
    let sources: std::collections::BTreeSet<String> = steps
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["source"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(sources.into_iter().collect::<Vec<_>>(), ["privileged", "relabel-1"]);
    let md = std::fs::read_to_string(run.join("report.md")).unwrap();
    assert!(md.contains("paper") && md.contains("Provenance audit"));
    assert!(md.contains("## Relabel rounds") && md.contains("| 0 | 1 |"), "the relabel rounds per seed:\n{md}");
    assert!(md.contains("## Stabilizer η") && md.contains("| 0 | routerlt |"), "η feasibility per seed:\n{md}");
    assert!(md.contains("### Faults (clamped actions apart from real faults)"), "{md}");
    // Re-running skips every completed stage.
    let again = routerlt()
        .args(["reproduce", "--task", "pick-place", "--seeds", "1", "--profile", "tiny", "--run"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(again.status.success());
    let md2 = std::fs::read_to_string(run.join("report.md")).unwrap();
    assert!(md.contains("| 0 | vla | ran |"), "the first run trains the generalist:\n{md}");
    assert!(!md2.contains("| ran |"), "a cached re-run must not redo any stage:\n{md2}");
    // …and still reports the wall time each stage took when it ran.
    let row = md2.lines().find(|l| l.starts_with("| 0 | vla | cached |")).expect("the generalist's timing row");
    assert!(!row.contains('–'), "a cached stage lost its recorded wall time: {row}");

    // vla@K with K beyond the generalist's horizon is refused, and the report keeps its entries.
    let before = std::fs::read_to_string(run.join("seed0").join("report.json")).unwrap();
    let k = routerlt()
        .args(["eval", "--method", "vla@1000", "--episodes", "1", "--run"])
        .arg(run.join("seed0"))
        .output()
        .unwrap();
    assert!(!k.status.success());
    assert!(String::from_utf8_lossy(&k.stderr).contains("exceeds the generalist's horizon"));
    assert_eq!(before, std::fs::read_to_string(run.join("seed0").join("report.json")).unwrap());

    // The demo's path: pack this seed's stack with its manifest, deploy it elsewhere, retrain routing, evaluate.
    let stack = dir.path().join("stack");
    let packed =
        routerlt().args(["demo", "--pack"]).arg(run.join("seed0")).arg("--stack").arg(&stack).output().unwrap();
    assert!(packed.status.success(), "{}", String::from_utf8_lossy(&packed.stderr));
    let demo = dir.path().join("demo");
    let deploy = || {
        routerlt()
            .args(["demo", "--episodes", "2", "--routing-episodes", "4", "--stack"])
            .arg(&stack)
            .arg("--run")
            .arg(&demo)
            .output()
            .unwrap()
    };
    let out = deploy();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "demo failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("vla@10") && stdout.contains("oracle-rlt") && stdout.contains("95 % CI"), "{stdout}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(demo.join("report.json")).unwrap()).unwrap();
    let n = r["methods"].as_array().unwrap().len() + r["skipped"].as_array().map_or(0, Vec::len);
    assert!(n >= 3, "VLA@10, oracle-RLT and RouteRLT are evaluated or skipped with a reason: {r}");
    // A shipped file that no longer matches its manifest is refused, naming it.
    std::fs::write(stack.join("encoder").join("model.safetensors"), b"corrupt").unwrap();
    std::fs::remove_dir_all(&demo).unwrap();
    let out = deploy();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("SHA-256"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn only_seed_trains_and_reports_that_seed_alone() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let tiny = |extra: &[&str]| {
        routerlt()
            .args(["reproduce", "--task", "pick-place", "--seeds", "2", "--profile", "tiny", "--run"])
            .arg(&run)
            .args(extra)
            .output()
            .unwrap()
    };
    let bad = tiny(&["--only-seed", "2"]);
    assert_eq!(bad.status.code(), Some(2), "a bad --only-seed is a usage error");
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--only-seed 2"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    // Without the ablations (the full tiny reproduction test covers them): their stages never run.
    let out = tiny(&["--only-seed", "1", "--no-ablations"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(run.join("seed1").join("vla").exists() && !run.join("seed0").exists());
    let seed1 = run.join("seed1");
    assert!(!seed1.join("image-only").exists() && !seed1.join("specialist-full-trajectory").exists());
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("report.json")).unwrap()).unwrap();
    let methods = report["methods"].as_array().unwrap();
    assert!(!methods.is_empty());
    assert!(methods.iter().all(|m| m["seed"] == 1), "only seed 1 was run: {methods:?}");
    let md = std::fs::read_to_string(run.join("report.md")).unwrap();
    assert!(md.starts_with("# RouteRLT reproduction — pick-place (tiny profile, seed(s) 1 of 2)"), "{md}");
    assert!(
        methods.iter().all(|m| m["method"] != "routerlt-image-only" && m["method"] != "full-trajectory-rl"),
        "{methods:?}"
    );
    // Another task over this run is refused before anything is touched.
    let before = std::fs::read(run.join("report.json")).unwrap();
    let other = routerlt()
        .args(["reproduce", "--task", "cable-insertion", "--seeds", "2", "--profile", "tiny", "--run"])
        .arg(&run)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&other.stderr);
    assert_eq!(other.status.code(), Some(2), "{err}");
    assert!(err.contains("holds results of pick-place"), "{err}");
    assert_eq!(std::fs::read(run.join("report.json")).unwrap(), before);
}

#[test]
fn stabilize_cli_contract() {
    let dir = tempfile::tempdir().unwrap();
    let eta = dir.path().join("eta.json");
    std::fs::write(&eta, r#"{"tau_enter":0.7,"tau_exit":0.3,"d_enter":2,"d_exit":1,"d_occ":0}"#).unwrap();
    let mut child = routerlt()
        .args(["stabilize", "--params"])
        .arg(&eta)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    child.stdin.take().unwrap().write_all(b"{\"p\": 0.9}\n{\"p\": 0.8}\n{\"p\": 0.1}\n").unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let lines: Vec<serde_json::Value> =
        String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[1]["phase"], "ACTIVE");
    assert_eq!(lines[1]["controller"], 1);
    assert_eq!(lines[2]["phase"], "POST");
    // Bad η: exit code 2, the file is named.
    std::fs::write(&eta, r#"{"tau_enter":0.2,"tau_exit":0.3,"d_enter":2,"d_exit":1,"d_occ":0}"#).unwrap();
    let out = routerlt().args(["stabilize", "--params"]).arg(&eta).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("eta.json"));
}

#[test]
fn train_vla_dagger_rounds_add_labelled_rollouts_and_steps() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    let out = routerlt()
        .args(["demos", "--episodes", "2", "--max-steps", "20", "--image-size", "32", "--quiet", "--out"])
        .arg(&demos)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let vla = dir.path().join("vla");
    let train = |extra: &[&str]| {
        routerlt()
            .args(["train", "vla", "--profile", "tiny", "--steps", "3", "--force", "--data"])
            .arg(&demos)
            .arg("--out")
            .arg(&vla)
            .args(extra)
            .output()
            .unwrap()
    };
    let out = train(&["--dagger-rounds", "1"]);
    assert_eq!(out.status.code(), Some(2), "DAgger without --task is a usage error");
    assert!(String::from_utf8_lossy(&out.stderr).contains("--task"));
    let out =
        train(&["--dagger-rounds", "2", "--dagger-episodes", "1", "--dagger-steps", "2", "--task", "pick-place"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(vla.join("train_report.json")).unwrap()).unwrap();
    assert_eq!(report["steps"], 3 + 2 * 2);
    let rounds = report["dagger"]["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 2);
    let added: u64 = rounds.iter().map(|r| r["frames"].as_u64().unwrap()).sum();
    assert!(added > 0);
    assert_eq!(report["frames"].as_u64().unwrap(), 40 + added, "2 demos × 20 frames plus the labelled rollouts");

    let out = train(&["--actions-per-query", "3"]);
    assert_eq!(out.status.code(), Some(2), "3 does not divide H = 50: a usage error");
    assert!(String::from_utf8_lossy(&out.stderr).contains("--actions-per-query"));
    let out = train(&["--actions-per-query", "5"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg: serde_json::Value = serde_json::from_slice(&std::fs::read(vla.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["config"]["actions_per_query"], 5, "the grouping is stored with the checkpoint");

    let out = train(&["--keypoint-hidden", "0"]);
    assert_eq!(out.status.code(), Some(2), "an empty keypoint stem is a usage error");
    assert!(String::from_utf8_lossy(&out.stderr).contains("--keypoint-hidden"));
    let out = train(&["--keypoint-hidden", "32", "--keypoint-activation", "gelu"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg: serde_json::Value = serde_json::from_slice(&std::fs::read(vla.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["config"]["keypoint_hidden"], 32, "the stem is stored with the checkpoint");
    assert_eq!(cfg["config"]["keypoint_activation"], "gelu");
}

#[test]
fn a_privileged_pose_specialist_trains_and_runs_oracle_routed_and_nowhere_else() {
    // The design table's upper-bound learner on the shipped stack's generalist and encoder, with a tiny budget.
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let stack = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo-stack");
    for part in ["vla", "encoder"] {
        std::fs::create_dir_all(run.join(part)).unwrap();
        for f in std::fs::read_dir(stack.join(part)).unwrap() {
            let f = f.unwrap();
            std::fs::copy(f.path(), run.join(part).join(f.file_name())).unwrap();
        }
    }
    let train = |extra: &[&str]| {
        routerlt()
            .args(["train", "specialist", "--task", "pick-place", "--phase", "pickup", "--run"])
            .arg(&run)
            .args(["--episodes", "2", "--warmup-episodes", "1", "--offline-updates", "10", "--eval-episodes", "1"])
            .args(["--min-buffer", "8", "--hidden", "16", "--batch", "8", "--seed", "5", "--force"])
            .args(["--item", "tomato sauce", "--privileged-pose"])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = train(&[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("specialist-pickup/config.json")).unwrap()).unwrap();
    let cfg = cfg.get("config").unwrap_or(&cfg);
    // q_t is the env's 8 values and the 4 of the pose.
    assert_eq!((cfg["proprio_dim"].as_u64(), cfg["privileged_pose"].as_bool()), (Some(12), Some(true)), "{cfg}");
    let eval = routerlt()
        .args(["eval", "--method", "oracle-rlt", "--episodes", "2", "--workers", "1", "--run"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    // A deployed method that is not oracle-routed would hand it a q_t without the pose: refused, naming the folder.
    let routing = routerlt().args(["collect", "routing", "--episodes", "2", "--run"]).arg(&run).output().unwrap();
    let err = String::from_utf8_lossy(&routing.stderr);
    assert!(!routing.status.success() && err.contains("specialist-pickup") && err.contains("privileged"), "{err}");
    // Recorded demonstrations hold no pose.
    let out = train(&["--offline-demos", "/nonexistent"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--offline-demos") && err.contains("pose"), "{err}");
}

#[test]
fn tiny_cable_reproduction_evaluates_every_method_under_both_protocols_with_traces_of_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let report = tiny_reproduction("cable-insertion", &run);
    assert_eq!(report["task"], "cable-insertion");
    let names = |key: &str| -> Vec<String> {
        report[key].as_array().into_iter().flatten().map(|m| m["method"].as_str().unwrap().to_string()).collect()
    };
    let (methods, isolated, skipped) = (names("methods"), names("isolated"), names("skipped"));
    for protocol in ["operator-aligned", "autonomous"] {
        // One generalist cadence on cable: no VLA@5 row.
        for m in ["vla@10", "oracle-self-route", "oracle-rlt", "routerlt", "routerlt-relabel"] {
            let name = format!("{m}@{protocol}");
            assert!(methods.contains(&name), "{name} was not evaluated: {methods:?} / skipped {skipped:?}");
            let trace = run.join("seed0").join("traces").join(format!("{m}@{protocol}-seed0.jsonl"));
            assert!(trace.is_file(), "no trace of its own for {name}: {}", trace.display());
        }
        assert!(!methods.contains(&format!("vla@5@{protocol}")));
        // The standardized insertion entry always exists; the replayed handovers exist when the tiny generalist
        // reaches the phase, and say why not otherwise.
        for m in ["vla@10", "oracle-rlt"] {
            let standardized = format!("{m}-entry-insertion-standardized@{protocol}");
            assert!(isolated.contains(&standardized), "{standardized}: {isolated:?}");
            for phase in ["pickup", "insertion"] {
                let replayed = format!("{m}-entry-{phase}@{protocol}");
                assert!(
                    isolated.contains(&replayed) || skipped.contains(&replayed),
                    "{replayed}: {isolated:?} / {skipped:?}"
                );
            }
        }
    }
    for m in report["methods"].as_array().unwrap().iter().chain(report["isolated"].as_array().unwrap()) {
        assert_eq!(m["provenance"]["violations"].as_u64().unwrap(), 0, "{}", m["method"]);
        assert!(m["episodes"].as_u64().unwrap() > 0);
    }
    for m in report["isolated"].as_array().unwrap() {
        let mode = m["entry_mode"].as_str().unwrap();
        let standardized = m["method"].as_str().unwrap().contains("-standardized@");
        assert_eq!(mode == "standardized", standardized, "{m}");
    }
    let md = std::fs::read_to_string(run.join("report.md")).unwrap();
    assert!(md.contains("## Protocol: operator-aligned") && md.contains("## Protocol: autonomous"), "{md}");
}
