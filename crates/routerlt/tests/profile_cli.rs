//! Through the binary: `reproduce --print-profile` prints a profile file that `reproduce --profile FILE` reads, and
//! a bad profile file is a usage error (exit code 2) naming the file and the field, before anything is written.

use std::process::{Command, Output};

fn routerlt(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_routerlt")).args(args).output().unwrap()
}

#[test]
fn a_printed_profile_is_a_profile_file_and_prints_back_the_same() {
    let out = routerlt(&["reproduce", "--print-profile", "demo"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(printed["name"], "demo");
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("demo.json");
    std::fs::write(&file, &out.stdout).unwrap();
    let again = routerlt(&["reproduce", "--print-profile", file.to_str().unwrap()]);
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
    assert_eq!(again.stdout, out.stdout);
}

#[test]
fn a_bad_profile_file_is_refused_naming_the_file_and_the_field_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let printed = routerlt(&["reproduce", "--print-profile", "tiny"]).stdout;
    let profile: serde_json::Value = serde_json::from_slice(&printed).unwrap();
    for (field, value, says) in [
        ("specialist_episodez", serde_json::json!(2), "specialist_episodez: unknown field"),
        ("image_size", serde_json::json!("large"), "image_size: invalid type: string"),
        ("eval_episodes", serde_json::json!(0), "eval_episodes: 0 is not in 1..=100000"),
    ] {
        let mut bad = profile.clone();
        bad[field] = value;
        let file = tmp.path().join(format!("{field}.json"));
        std::fs::write(&file, bad.to_string()).unwrap();
        let out = routerlt(&["reproduce", "--profile", file.to_str().unwrap(), "--run", run.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(&format!("--profile {}: {says}", file.display())), "{err}");
        assert!(!run.exists(), "a refused profile leaves no run directory");
    }
    let out = routerlt(&["reproduce", "--print-profile", "/nonexistent/profile.json"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("neither a profile name"));
}
