//! Fuzzing the LeRobot dataset reader on stable Rust: a tiny dataset written by this crate's own writer, then its
//! `meta/info.json` mutated structurally (a JSON value replaced by an edge value, removed, added) and byte by byte,
//! and the bytes of each parquet file (data, episodes, tasks) mutated. Every case opens the dataset, reads every
//! episode and decodes every image: each must succeed or return a `DataError`, never panic. Case counts are in
//! the test names; proptest reports (and shrinks) any input that panics.

use proptest::prelude::*;
use routerlt_core::{ControllerId, Image, Observation};
use routerlt_data::Existing;
use routerlt_data::lerobot::{DatasetConfig, DatasetWriter, FrameRecord, LeRobotDataset};
use routerlt_fuzz::{Op3, mutate_bytes, mutate_value};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const INFO: &str = "meta/info.json";
const DATA: &str = "data/chunk-000/file-000.parquet";
const EPISODES: &str = "meta/episodes/chunk-000/file-000.parquet";
const TASKS: &str = "meta/tasks.parquet";

/// A two-episode dataset (3 + 2 frames, two 4×4 cameras) written once per test binary; every test works on its
/// own copy.
fn pristine() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("ds");
        let cfg = DatasetConfig {
            fps: 20,
            robot_type: Some("fuzz".into()),
            state_dim: 3,
            state_names: None,
            action_dim: 2,
            action_names: Some(vec!["x".into(), "y".into()]),
            cameras: vec![(4, 4), (4, 4)],
            phase_names: vec!["a".into(), "b".into()],
            phase_map: vec![],
            data_files_size_in_mb: 100.0,
            chunks_size: 1000,
        };
        let mut w = DatasetWriter::create(&root, cfg, Existing::Fail).unwrap();
        for (e, len) in [3u64, 2].into_iter().enumerate() {
            for t in 0..len {
                let img = |name: &str, k: u8| Image {
                    name: name.into(),
                    width: 4,
                    height: 4,
                    rgb: (0..48).map(|i| (i as u8).wrapping_mul(k).wrapping_add(t as u8)).collect(),
                };
                let obs = Observation {
                    t,
                    images: vec![img("agentview", 7), img("wrist", 13)],
                    proprio: vec![0.1 * t as f32, -0.5, e as f32],
                    instruction: if e == 0 { "pick up the butter".into() } else { "pick up the milk".into() },
                };
                w.add_frame(&FrameRecord {
                    observation: &obs,
                    action: &[0.25, -0.75],
                    reward: 0.0,
                    done: t + 1 == len,
                    privileged_phase: Some((t % 2) as u32),
                    controller: ControllerId(0),
                })
                .unwrap();
            }
            w.end_episode(e == 0).unwrap();
        }
        w.finish().unwrap();
        (d, root)
    })
    .1
}

/// A private copy of the pristine dataset.
fn copy() -> (tempfile::TempDir, PathBuf) {
    fn cp(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_dir() {
                cp(&e.path(), &to.join(e.file_name()));
            } else {
                std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
            }
        }
    }
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("ds");
    cp(pristine(), &root);
    (d, root)
}

/// Open, read every episode, decode every image. `Err` is fine; a panic fails the test.
fn read_everything(root: &Path) -> Result<usize, String> {
    let ds = LeRobotDataset::open(root).map_err(|e| e.to_string())?;
    let eps = ds.read_all().map_err(|e| e.to_string())?;
    let mut decoded = 0;
    for ep in &eps {
        for c in 0..ds.image_keys().len() {
            for t in 0..ep.len {
                ep.decode_image(&ds, c, t).map_err(|e| e.to_string())?;
                decoded += 1;
            }
        }
    }
    for e in 0..ds.episodes().len() as u64 {
        ds.read_episode(e).map_err(|e| e.to_string())?;
    }
    Ok(decoded)
}

/// Edge values a JSON value is replaced by.
fn edge_values() -> Vec<Value> {
    serde_json::from_str(
        r#"[null, true, false, 0, -1, 1, 2, 3, 4294967295, 4294967296, 18446744073709551615, -9223372036854775808,
            0.5, -0.0, 1e39, -1e39, 1e300, "", "v3.0", "v2.1", "image", "video", "float32", "int64", "bool",
            "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "data/{chunk_index}/../../{file_index}",
            "/nonexistent/{file_index:65535d}", "{chunk_index:099999d}", "{chunk_index:", "{", "}{",
            "meta/info.json",
            [], [0], [4, 4, 3], [4, 4, 4], [4, 4], [1, 1, 1], [0, 0, 3], [4294967296, 4294967296, 3], [3, 3],
            [18446744073709551615], {}, {"dtype": "image", "shape": [4, 4, 3]},
            {"dtype": "float32", "shape": [0]}]"#,
    )
    .unwrap()
}

/// Where a byte edit lands: even positions anywhere, odd ones in the last 64 bytes, where a parquet footer keeps
/// its metadata length and the end of its metadata.
fn footer_heavy(pos: usize, n: usize) -> usize {
    if pos.is_multiple_of(2) { (pos / 2) % n } else { n - 1 - (pos / 2) % n.min(64) }
}

/// Little-endian u32 edge values a byte edit may write (a thrift length, an offset).
fn edge_words() -> Vec<Vec<u8>> {
    [0u32, 1, 0x7fff_ffff, 0xffff_ffff, 0x8000_0000, 0x0001_0000].map(|w| w.to_le_bytes().to_vec()).to_vec()
}

#[test]
fn the_unmutated_dataset_reads_back_with_every_image() {
    let (_d, root) = copy();
    assert_eq!(read_everything(&root), Ok(2 * 5));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// 256 cases: one to four structural mutations of meta/info.json.
    #[test]
    fn fuzz_lerobot_info_json_structural_mutations_never_panic_256_cases(
        edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<usize>()), 1..5),
    ) {
        let (_d, root) = copy();
        let mut info: Value = serde_json::from_slice(&std::fs::read(root.join(INFO)).unwrap()).unwrap();
        for (target, op, pick) in edits {
            mutate_value(&mut info, target, op, pick, &edge_values(), Op3::Scale(&[-1.0, 1e6, 1e-6, 0.5]));
        }
        let text = info.to_string();
        std::fs::write(root.join(INFO), text).unwrap();
        let _ = read_everything(&root);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    /// 128 cases: one to six byte edits of meta/info.json (broken JSON, invalid UTF-8).
    #[test]
    fn fuzz_lerobot_info_json_byte_mutations_never_panic_128_cases(
        edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..7),
    ) {
        let (_d, root) = copy();
        let mut bytes = std::fs::read(root.join(INFO)).unwrap();
        mutate_bytes(&mut bytes, &edits, footer_heavy, &edge_words());
        std::fs::write(root.join(INFO), bytes).unwrap();
        let _ = read_everything(&root);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 384, ..ProptestConfig::default() })]

    /// 384 cases: one to eight byte edits of one parquet file (the frames, the episodes or the tasks).
    #[test]
    fn fuzz_lerobot_parquet_byte_mutations_never_panic_384_cases(
        file in 0usize..3,
        edits in prop::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..9),
    ) {
        let (_d, root) = copy();
        let path = root.join([DATA, EPISODES, TASKS][file]);
        let mut bytes = std::fs::read(&path).unwrap();
        mutate_bytes(&mut bytes, &edits, footer_heavy, &edge_words());
        std::fs::write(&path, bytes).unwrap();
        let _ = read_everything(&root);
    }
}

/// Found by the structural fuzzing: a shape whose product overflows `usize`
/// (`"observation.state": {"shape": [4294967296, 4294967296, 3]}`) is an error naming the feature, not an overflow.
#[test]
fn a_state_shape_whose_product_overflows_is_an_error_not_a_panic() {
    let (_d, root) = copy();
    let mut info: Value = serde_json::from_slice(&std::fs::read(root.join(INFO)).unwrap()).unwrap();
    info["features"]["observation.state"]["shape"] = serde_json::json!([4294967296u64, 4294967296u64, 3]);
    std::fs::write(root.join(INFO), info.to_string()).unwrap();
    assert!(read_everything(&root).is_err());
}

/// `info::format_chunk_path` takes the zero-padded width of `{chunk_index:0Nd}` from info.json's `data_path`; a
/// width above 65535 would panic in `format!` ("Formatting argument out of range"), so it is clamped and the
/// dataset fails to open on the missing file instead.
#[test]
fn a_data_path_template_with_a_huge_width_is_an_error_not_a_panic() {
    let (_d, root) = copy();
    let mut info: Value = serde_json::from_slice(&std::fs::read(root.join(INFO)).unwrap()).unwrap();
    info["data_path"] = Value::from("data/chunk-{chunk_index:099999d}/file-{file_index:03d}.parquet");
    std::fs::write(root.join(INFO), info.to_string()).unwrap();
    assert!(read_everything(&root).is_err());
}
