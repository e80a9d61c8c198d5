//! Our `meta/episodes` table against what LeRobot's own writer produces for the same features, column by column:
//! `tests/data/lerobot-episodes-reference.json`, recorded by `scripts/lerobot-episodes-reference.py` (LeRobot's
//! `LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize` on our features). `datasets` loads all
//! episodes files with the first file's schema, so an episode LeRobot appends to one of our datasets loads only
//! if every type here is the same.

use super::stats::StatKind;
use super::tests::obs;
use super::*;
use crate::atomic::Existing;
use arrow_array::{Array, ListArray, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_core::ControllerId;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

fn reference() -> Value {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/lerobot-episodes-reference.json");
    serde_json::from_slice(&std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

/// The type as pyarrow prints it (`list<element: double>`), which is how the reference records it.
fn pa_type(t: &DataType) -> String {
    match t {
        DataType::Int64 => "int64".into(),
        DataType::Float64 => "double".into(),
        DataType::Float32 => "float".into(),
        DataType::Boolean => "bool".into(),
        DataType::Utf8 => "string".into(),
        DataType::List(f) => format!("list<{}: {}>", f.name(), pa_type(f.data_type())),
        other => format!("{other:?}"),
    }
}

/// Nesting of row 0's value: `[3, 1, 1]` for an image statistic, `[d]` for a vector one.
fn shape_of_first(a: &dyn Array) -> Vec<usize> {
    let mut shape = vec![];
    let mut cur: std::sync::Arc<dyn Array> = arrow_array::make_array(a.to_data());
    while let Some(l) = cur.as_any().downcast_ref::<ListArray>() {
        let v = l.value(0);
        shape.push(v.len());
        cur = v;
    }
    shape
}

/// A dataset with the reference's features (the cameras, state and action dims of `routerlt demos`).
fn write_like_reference(root: &Path, features: &serde_json::Map<String, Value>) -> DatasetConfig {
    let dim = |k: &str| features[k]["shape"][0].as_u64().unwrap() as usize;
    let cams: Vec<(u32, u32)> = features
        .iter()
        .filter(|(_, f)| f["dtype"] == "image")
        .map(|(_, f)| (f["shape"][0].as_u64().unwrap() as u32, f["shape"][1].as_u64().unwrap() as u32))
        .collect();
    let cfg = DatasetConfig {
        fps: 20,
        robot_type: Some("test".into()),
        state_dim: dim("observation.state"),
        state_names: None,
        action_dim: dim("action"),
        action_names: None,
        cameras: cams.clone(),
        phase_names: vec!["a".into(), "b".into()],
        phase_map: vec![],
        data_files_size_in_mb: 100.0,
        chunks_size: 1000,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut w = DatasetWriter::create(root, cfg.clone(), Existing::Fail).unwrap();
    let (h, wd) = cams[0];
    for len in [4, 3] {
        for t in 0..len {
            let mut o = obs(&mut rng, t, h, wd, "task");
            o.proprio = (0..cfg.state_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let a: Vec<f32> = (0..cfg.action_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let fr = FrameRecord {
                observation: &o,
                action: &a,
                reward: 0.0,
                done: t + 1 == len,
                privileged_phase: Some((t % 2) as u32),
                controller: ControllerId((t % 2) as u8),
            };
            w.add_frame(&fr).unwrap();
        }
        w.end_episode(true).unwrap();
    }
    w.finish().unwrap();
    cfg
}

fn episodes_batch(root: &Path) -> RecordBatch {
    let f = std::fs::File::open(root.join("meta/episodes/chunk-000/file-000.parquet")).unwrap();
    let mut r = ParquetRecordBatchReaderBuilder::try_new(f).unwrap().build().unwrap();
    r.next().unwrap().unwrap()
}

#[test]
fn episodes_table_has_lerobot_writers_type_and_shape_for_every_column() {
    let reference = reference();
    let features = reference["features"].as_object().unwrap();
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("ds");
    let cfg = write_like_reference(&root, features);
    // The same features (names, dtypes, shapes) as LeRobot was given, or the comparison below means nothing.
    let ours: BTreeMap<String, (String, Vec<usize>)> =
        cfg.features().into_iter().map(|(k, f)| (k, (f.dtype, f.shape))).collect();
    let theirs: BTreeMap<String, (String, Vec<usize>)> = features
        .iter()
        .map(|(k, f)| {
            (k.clone(), (f["dtype"].as_str().unwrap().into(), serde_json::from_value(f["shape"].clone()).unwrap()))
        })
        .collect();
    assert_eq!(ours, theirs);

    let batch = episodes_batch(&root);
    let schema = batch.schema();
    let columns = reference["columns"].as_object().unwrap();
    let mut mismatches = vec![];
    for (name, want) in columns {
        let Some(col) = batch.column_by_name(name) else {
            mismatches.push(format!("{name}: missing"));
            continue;
        };
        let got_type = pa_type(col.data_type());
        if got_type != want["type"].as_str().unwrap() {
            mismatches.push(format!("{name}: type {got_type}, LeRobot writes {}", want["type"]));
        }
        if let Some(shape) = want["shape"].as_array() {
            let shape: Vec<usize> = shape.iter().map(|v| v.as_u64().unwrap() as usize).collect();
            let got = shape_of_first(col.as_ref());
            if got != shape {
                mismatches.push(format!("{name}: shape {got:?}, LeRobot writes {shape:?}"));
            }
        }
    }
    assert!(mismatches.is_empty(), "{} column(s) differ:\n{}", mismatches.len(), mismatches.join("\n"));
    // Our one extra column: LeRobot's file lacks it and `datasets` fills it with nulls there.
    let extra: Vec<&str> =
        schema.fields().iter().map(|f| f.name().as_str()).filter(|n| !columns.contains_key(*n)).collect();
    assert_eq!(extra, ["success"]);
}

/// Video features, which our writer does not produce: LeRobot stores their statistics as it stores an image's,
/// and so would [`StatKind::of_dtype`]`("video")` columns.
#[test]
fn video_statistics_would_be_written_as_lerobot_writes_them() {
    let reference = reference();
    let vid = reference["video_columns"].as_object().unwrap();
    let stats: Vec<(&String, &Value)> =
        vid.iter().filter(|(k, _)| k.starts_with("stats/observation.images.") && !k.ends_with("/count")).collect();
    assert_eq!(stats.len(), 18, "two cameras × nine statistics besides count");
    for (k, want) in stats {
        let stat = k.rsplit('/').next().unwrap();
        let a = super::writer::stat_column(StatKind::of_dtype("video"), stat, &[vec![0.5; 3]]);
        assert_eq!(pa_type(a.data_type()), want["type"].as_str().unwrap(), "{k}");
        let shape: Vec<usize> = serde_json::from_value(want["shape"].clone()).unwrap();
        assert_eq!(shape_of_first(a.as_ref()), shape, "{k}");
    }
}
