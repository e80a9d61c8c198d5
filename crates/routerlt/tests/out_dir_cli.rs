//! Through the binary: no command deletes or replaces a folder or file it did not create (issue 21, item 1), and
//! `stabilize` refuses posteriors that are not probabilities (item 5). Every refusal is exit code 2, names the path
//! or line and what was found, and leaves everything as it was. The run directory here is a stand-in (the checks
//! come before any work, so its artifacts need only look like ones).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn routerlt(args: &[&str], paths: &[(&str, &Path)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_routerlt"));
    c.args(args);
    for (flag, p) in paths {
        c.arg(flag).arg(p);
    }
    c.output().unwrap()
}

/// Exit code 2 and the stderr, which must name `needle`.
fn refused(out: &Output, needle: &str) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "expected a usage error, got {:?}: {err}", out.status);
    assert!(err.contains(needle), "{needle:?} not in: {err}");
    err
}

/// Every file under `root` with its bytes, folders as empty entries.
fn snapshot(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            if p.is_dir() {
                out.insert(rel, Vec::new());
                stack.push(p);
            } else {
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// A stand-in run directory: a dataset, a VLA and an encoder checkpoint, a router, traces and a report.
fn run_dir(root: &Path) -> PathBuf {
    let run = root.join("run");
    let write = |rel: &str, bytes: &[u8]| {
        let p = run.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    };
    write("demos/meta/info.json", br#"{"codebase_version": "v3.0"}"#);
    write("demos/data/chunk-000/file-000.parquet", b"PAR1");
    write("vla/config.json", br#"{"kind": "vla", "format_version": 1, "config": {}}"#);
    write("vla/model.safetensors", b"weights");
    write("encoder/config.json", br#"{"kind": "encoder", "format_version": 1, "config": {}}"#);
    write("encoder/model.safetensors", b"weights");
    write("router/config.json", br#"{"kind": "router", "format_version": 1, "config": {}}"#);
    write("traces/routerlt-seed0.jsonl", b"{}\n");
    write("report.json", br#"{"task": "pick-place", "methods": []}"#);
    run
}

#[test]
fn training_commands_refuse_a_run_directory_as_out_and_leave_it_untouched() {
    let d = tempfile::tempdir().unwrap();
    let run = run_dir(d.path());
    let before = snapshot(d.path());
    let (demos, vla) = (run.join("demos"), run.join("vla"));
    // `train vla --out RUN` (meant RUN/vla): the issue's lost run directory.
    let out =
        routerlt(&["train", "vla", "--profile", "tiny", "--steps", "2"], &[("--data", &demos), ("--out", &run)]);
    let err =
        refused(&out, &format!("--out {}: holds demos/, encoder/, report.json, router/, traces/", run.display()));
    assert!(err.contains("which is not a VLA checkpoint"), "{err}");
    // `train encoder --out RUN/vla`: the generalist it reads.
    let out =
        routerlt(&["train", "encoder", "--steps", "2"], &[("--vla", &vla), ("--data", &demos), ("--out", &vla)]);
    refused(&out, "holds a checkpoint of kind `vla`");
    // `demos --force --out RUN`: --force replaces a dataset, never a run directory.
    let out = routerlt(&["demos", "--episodes", "1", "--quiet", "--force"], &[("--out", &run)]);
    refused(&out, "which is not a dataset (meta/info.json)");
    // `train router --run RUN/..`: its `router/` folder would be a run directory.
    let parent = run.parent().unwrap().to_path_buf();
    std::fs::rename(&run, parent.join("router")).unwrap();
    let out = routerlt(&["train", "router"], &[("--run", &parent)]);
    refused(&out, "which is not a router checkpoint");
    std::fs::rename(parent.join("router"), &run).unwrap();
    assert!(snapshot(d.path()) == before, "a refused command changed the run directory");
}

#[test]
fn a_plain_file_as_out_is_refused_before_any_work_and_kept() {
    let d = tempfile::tempdir().unwrap();
    let file = d.path().join("notes.txt");
    std::fs::write(&file, b"precious").unwrap();
    let missing = d.path().join("no-such-dataset");
    for (args, paths) in [
        (vec!["train", "vla"], vec![("--data", &missing), ("--out", &file)]),
        (vec!["train", "encoder"], vec![("--vla", &missing), ("--data", &missing), ("--out", &file)]),
        (vec!["demos", "--episodes", "1", "--quiet", "--force"], vec![("--out", &file)]),
    ] {
        let paths: Vec<(&str, &Path)> = paths.into_iter().map(|(f, p)| (f, p.as_path())).collect();
        let out = routerlt(&args, &paths);
        refused(&out, &format!("--out {}: is a plain file (8 bytes), not a folder", file.display()));
    }
    std::fs::write(d.path().join("router"), b"precious").unwrap();
    refused(&routerlt(&["train", "router"], &[("--run", d.path())]), "router: is a plain file (8 bytes)");
    assert_eq!(std::fs::read(&file).unwrap(), b"precious");
    let names: Vec<_> = std::fs::read_dir(d.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 2, "no hidden copy was left next to the files: {names:?}");
}

#[test]
fn demos_replace_a_dataset_only_with_force() {
    let d = tempfile::tempdir().unwrap();
    let run = run_dir(d.path());
    let demos = run.join("demos");
    let before = snapshot(&demos);
    let args = ["demos", "--episodes", "1", "--max-steps", "5", "--image-size", "16", "--quiet"];
    refused(&routerlt(&args, &[("--out", &demos)]), "already holds a dataset (meta/info.json); pass --force");
    assert!(snapshot(&demos) == before);
    let out = routerlt(&[&args[..], &["--force"]].concat(), &[("--out", &demos)]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    routerlt_data::lerobot::LeRobotDataset::open(&demos).unwrap();
    // An empty folder is written without --force.
    let empty = d.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let out = routerlt(&args, &[("--out", &empty)]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn stabilize_refuses_posteriors_that_are_not_probabilities_echoing_what_was_written() {
    let d = tempfile::tempdir().unwrap();
    let eta = d.path().join("eta.json");
    let stabilize = |eta_json: &str, input: &str| {
        std::fs::write(&eta, eta_json).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_routerlt"))
            .args(["stabilize", "--params"])
            .arg(&eta)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        use std::io::Write;
        // A refusal of the parameters can come before stdin is read, so the
        // child may already be gone: a broken pipe here is that refusal, and
        // the assertions below read it from the child's status and stderr.
        match child.stdin.take().unwrap().write_all(input.as_bytes()) {
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {}
            r => r.unwrap(),
        }
        child.wait_with_output().unwrap()
    };
    let ok = r#"{"tau_enter":0.7,"tau_exit":0.3,"d_enter":2,"d_exit":1,"d_occ":0}"#;
    let err =
        refused(&stabilize(ok, "{\"p\":[0.9,0.9,0.9]}\n"), "line 1: the posterior [0.9, 0.9, 0.9] sums to 2.7");
    assert!(err.contains(r#"{"p":[0.9,0.9,0.9]}"#), "{err}");
    let err = refused(&stabilize(ok, "{\"p\": 0.5}\n{\"p\":1e39}\n"), "line 2: p = 1e39 is not a probability");
    assert!(!err.contains("inf"), "{err}");
    let extra = ok.replace("\"d_occ\":0", "\"d_occ\":0,\"d_occupancy\":3");
    refused(&stabilize(&extra, "{\"p\": 0.5}\n"), "unknown field `d_occupancy`");
    let out = stabilize(ok, "{\"p\": [0.2, 0.7, 0.1]}\n");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn sizes_beyond_their_bounds_are_usage_errors_before_any_work() {
    let root = tempfile::tempdir().unwrap();
    let run = run_dir(root.path());
    let before = snapshot(&run);
    let cases: [(&[&str], &str); 5] = [
        (&["train", "router", "--window", "100000"], "--window"),
        (&["train", "vla", "--batch-size", "100000000", "--out", "/nonexistent/vla"], "--batch-size"),
        (&["train", "encoder", "--d-z", "40000", "--out", "/nonexistent/enc"], "--d-z"),
        (&["train", "specialist", "--task", "pick-place", "--phase", "pickup", "--hidden", "100000"], "--hidden"),
        (&["eval", "--method", "vla@10", "--image-size", "100000"], "--image-size"),
    ];
    let (demos, vla) = (run.join("demos"), run.join("vla"));
    let (run_s, demos_s, vla_s) = (run.to_str().unwrap(), demos.to_str().unwrap(), vla.to_str().unwrap());
    for (args, flag) in cases {
        let mut all = args.to_vec();
        if !all.contains(&"--out") {
            all.extend(["--run", run_s]);
        } else {
            all.extend(["--data", demos_s]);
            if args[1] == "encoder" {
                all.extend(["--vla", vla_s]);
            }
        }
        let err = refused(&routerlt(&all, &[]), flag);
        assert!(err.contains("is not in"), "{err}");
    }
    assert_eq!(snapshot(&run), before);
}

#[test]
fn single_file_outputs_replace_only_their_own_kind_and_only_with_force() {
    let root = tempfile::tempdir().unwrap();
    let notes = root.path().join("notes.txt");
    std::fs::write(&notes, b"my notes").unwrap();
    let png = root.path().join("scene.png");
    let render = |out: &Path, force: bool| {
        let mut a = vec!["env", "render", "--task", "pick-place", "--size", "16"];
        if force {
            a.push("--force");
        }
        routerlt(&a, &[("--out", out)])
    };
    assert!(render(&png, false).status.success());
    refused(&render(&png, false), "pass --force");
    assert!(render(&png, true).status.success());
    refused(&render(&notes, true), "is not a PNG image");
    // analyze: a trace, then its analysis; a user's file at --out is never replaced.
    let trace = root.path().join("t.jsonl");
    std::fs::write(&trace, b"").unwrap();
    refused(
        &routerlt(&["analyze", "--force"], &[("--traces", &trace), ("--out", &notes)]),
        "not a routing analysis",
    );
    assert_eq!(std::fs::read(&notes).unwrap(), b"my notes");
}
