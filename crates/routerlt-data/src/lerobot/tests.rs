//! Round trips and error cases of the writer and the reader, on synthetic frames.

use super::columns as col;
use super::*;
use crate::atomic::Existing;
use crate::error::DataError;
use arrow_array::builder::{BinaryBuilder, ListBuilder, StringBuilder};
use arrow_array::{Array, ArrayRef, Float32Array, Int64Array, RecordBatch, StringArray, StructArray};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_core::{ControllerId, Image, Observation};
use std::path::Path;
use std::sync::Arc;

/// Observations and actions written per episode.
pub(crate) type Written = Vec<(Vec<Observation>, Vec<Vec<f32>>)>;

pub(crate) fn config(h: u32, w: u32) -> DatasetConfig {
    DatasetConfig {
        fps: 20,
        robot_type: Some("test".into()),
        state_dim: 3,
        state_names: None,
        action_dim: 2,
        action_names: Some(vec!["x".into(), "y".into()]),
        cameras: vec![(h, w), (h, w)],
        phase_names: vec!["a".into(), "b".into()],
        phase_map: vec![],
        data_files_size_in_mb: 100.0,
        chunks_size: 1000,
    }
}

pub(crate) fn obs(rng: &mut ChaCha8Rng, t: u64, h: u32, w: u32, task: &str) -> Observation {
    let img = |rng: &mut ChaCha8Rng, name: &str| Image {
        name: name.into(),
        width: w,
        height: h,
        rgb: (0..h * w * 3).map(|_| rng.random::<u8>()).collect(),
    };
    Observation {
        t,
        images: vec![img(rng, "agentview"), img(rng, "wrist")],
        proprio: (0..3).map(|_| rng.random_range(-1.0..1.0)).collect(),
        instruction: task.into(),
    }
}

/// Writes `lens.len()` episodes; returns what was written per episode: (observations, actions).
pub(crate) fn write_synthetic(
    root: &Path,
    cfg: DatasetConfig,
    lens: &[usize],
    seed: u64,
) -> (DatasetSummary, Written) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (h, w) = cfg.cameras[0];
    let mut wr = DatasetWriter::create(root, cfg, Existing::Fail).unwrap();
    let mut all = vec![];
    for (e, len) in lens.iter().enumerate() {
        let task = if e % 2 == 0 { "pick up the butter" } else { "pick up the milk" };
        let mut o = vec![];
        let mut a = vec![];
        for t in 0..*len {
            let ob = obs(&mut rng, t as u64, h, w, task);
            let act = vec![rng.random_range(-1.0..1.0), t as f32];
            wr.add_frame(&FrameRecord {
                observation: &ob,
                action: &act,
                reward: if t + 1 == *len { 1.0 } else { 0.0 },
                done: t + 1 == *len,
                privileged_phase: if t < 2 { None } else { Some((t % 2) as u32) },
                controller: ControllerId((t % 3) as u8),
            })
            .unwrap();
            o.push(ob);
            a.push(act);
        }
        wr.end_episode(e % 3 != 1).unwrap();
        all.push((o, a));
    }
    (wr.finish().unwrap(), all)
}

#[test]
fn round_trip_preserves_every_column() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("ds");
    let (sum, written) = write_synthetic(&root, config(6, 8), &[5, 3, 7], 1);
    assert_eq!((sum.episodes, sum.frames, sum.successes, sum.data_files), (3, 15, 2, 1));
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.tasks(), ["pick up the butter", "pick up the milk"]);
    assert_eq!(ds.image_keys(), ["observation.images.image", "observation.images.image2"]);
    assert_eq!(ds.info().total_frames, 15);
    assert_eq!(ds.info().splits["train"], "0:3");
    let eps = ds.read_all().unwrap();
    for (e, (frames, (obs, acts))) in eps.iter().zip(&written).enumerate() {
        assert_eq!(frames.len, obs.len());
        assert_eq!(ds.episodes()[e].success, Some(e % 3 != 1));
        assert_eq!(ds.episodes()[e].tasks, vec![obs[0].instruction.clone()]);
        for (t, (o, a)) in obs.iter().zip(acts).enumerate() {
            assert_eq!(&frames.state[t * 3..t * 3 + 3], &o.proprio[..]);
            assert_eq!(&frames.action[t * 2..t * 2 + 2], &a[..]);
            assert_eq!(frames.timestamp[t], t as f32 / 20.0);
            assert_eq!(ds.tasks()[frames.task_index[t] as usize], o.instruction);
            for c in 0..2 {
                assert_eq!(frames.decode_image(&ds, c, t).unwrap(), o.images[c].rgb);
            }
            let phase = if t < 2 { -1 } else { (t % 2) as i64 };
            assert_eq!(frames.privileged_phase.as_ref().unwrap()[t], phase);
            assert_eq!(frames.controller.as_ref().unwrap()[t], (t % 3) as i64);
            assert_eq!(frames.done.as_ref().unwrap()[t], t + 1 == obs.len());
        }
        assert_eq!(ds.read_episode(e as u64).unwrap(), *frames);
    }
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(stats["action"]["max"][1], 6.0, "max of the t component over all frames");
    assert_eq!(stats["action"]["count"][0], 15);
    assert_eq!(stats["observation.images.image"]["mean"].as_array().unwrap().len(), 3);
}

#[test]
fn same_seed_writes_identical_bytes() {
    let d = tempfile::tempdir().unwrap();
    write_synthetic(&d.path().join("a"), config(4, 4), &[3, 4], 9);
    write_synthetic(&d.path().join("b"), config(4, 4), &[3, 4], 9);
    for f in [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
    ] {
        assert_eq!(
            std::fs::read(d.path().join("a").join(f)).unwrap(),
            std::fs::read(d.path().join("b").join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn files_roll_over_at_the_size_limit_and_chunks_at_chunks_size() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("ds");
    let mut cfg = config(16, 16);
    // Random 16x16 images do not compress: ~1.5 KB per PNG, 2 cameras × 4 frames ≈ 12 KB per episode.
    cfg.data_files_size_in_mb = 0.015;
    cfg.chunks_size = 2;
    let (sum, _) = write_synthetic(&root, cfg, &[4, 4, 4, 4, 4], 2);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert!(sum.data_files >= 3, "{sum:?}");
    assert!(root.join("data/chunk-001/file-000.parquet").is_file());
    let mut files: Vec<_> = ds.episodes().iter().map(|e| (e.chunk_index, e.file_index)).collect();
    files.dedup();
    assert_eq!(files.len() as u64, sum.data_files);
    for (c, f) in &files {
        assert!(*f < 2, "chunks_size 2 means file indices 0 and 1 only, got {c}/{f}");
    }
    assert_eq!(ds.read_all().unwrap().iter().map(|e| e.len).sum::<usize>(), 20);
}

#[test]
fn unfinished_writer_leaves_no_dataset() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("ds");
    {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut w = DatasetWriter::create(&root, config(4, 4), Existing::Fail).unwrap();
        let o = obs(&mut rng, 0, 4, 4, "t");
        let f = FrameRecord {
            observation: &o,
            action: &[0.0, 0.0],
            reward: 0.0,
            done: false,
            privileged_phase: None,
            controller: ControllerId::GENERALIST,
        };
        w.add_frame(&f).unwrap();
        w.end_episode(true).unwrap();
        w.add_frame(&f).unwrap();
        // Simulates a kill: the writer goes away without finish().
    }
    assert!(!root.exists());
    assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 0, "temp dir removed on drop");
}

#[test]
fn discarded_episode_leaves_no_trace() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("ds");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut w = DatasetWriter::create(&root, config(4, 4), Existing::Fail).unwrap();
    for (task, keep) in [("kept", true), ("dropped", false), ("kept too", true)] {
        for t in 0..3 {
            let o = obs(&mut rng, t, 4, 4, task);
            let f = FrameRecord {
                observation: &o,
                action: &[0.0, t as f32],
                reward: 0.0,
                done: t == 2,
                privileged_phase: None,
                controller: ControllerId::GENERALIST,
            };
            w.add_frame(&f).unwrap();
        }
        if keep {
            w.end_episode(true).unwrap();
        } else {
            w.discard_episode();
        }
    }
    w.finish().unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.episodes().len(), 2);
    assert_eq!(ds.episodes()[1].from, 3, "indices stay contiguous after a discard");
    assert_eq!(ds.episodes()[1].tasks, vec!["kept too".to_string()]);
    assert_eq!(ds.tasks(), ["kept", "kept too"], "a discarded episode registers no task");
}

#[test]
fn bad_frames_are_rejected_with_the_reason() {
    let d = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut w = DatasetWriter::create(d.path().join("ds"), config(4, 4), Existing::Fail).unwrap();
    let o = obs(&mut rng, 0, 4, 4, "t");
    let mut f = FrameRecord {
        observation: &o,
        action: &[0.0],
        reward: 0.0,
        done: false,
        privileged_phase: None,
        controller: ControllerId::GENERALIST,
    };
    assert!(w.add_frame(&f).unwrap_err().to_string().contains("action has 1 components"));
    f.action = &[f32::NAN, 0.0];
    assert!(w.add_frame(&f).unwrap_err().to_string().contains("non-finite"));
    let small = obs(&mut rng, 0, 2, 4, "t");
    f.observation = &small;
    f.action = &[0.0, 0.0];
    assert!(w.add_frame(&f).unwrap_err().to_string().contains("4x2"));
    assert!(w.end_episode(true).is_err(), "no frames were accepted");
    assert!(matches!(w.finish(), Err(DataError::BadInput(_))));
}

#[test]
fn existing_output_is_refused_up_front() {
    let d = tempfile::tempdir().unwrap();
    let e = DatasetWriter::create(d.path(), config(4, 4), Existing::Fail).err().unwrap().to_string();
    assert!(e.contains("already exists"), "{e}");
}

fn set_info(root: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = root.join("meta/info.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
}

fn written(d: &Path) -> std::path::PathBuf {
    let root = d.join("ds");
    write_synthetic(&root, config(4, 4), &[3, 2], 5);
    root
}

#[test]
fn v21_dataset_is_unsupported_naming_info_json() {
    let d = tempfile::tempdir().unwrap();
    let root = written(d.path());
    set_info(&root, |v| v["codebase_version"] = "v2.1".into());
    let e = LeRobotDataset::open(&root).unwrap_err();
    let s = e.to_string();
    assert!(
        matches!(e, DataError::Unsupported { .. }) && s.contains("meta/info.json") && s.contains("v2.1"),
        "{s}"
    );
}

#[test]
fn v21_layout_without_info_is_recognized() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("old");
    std::fs::create_dir_all(root.join("meta")).unwrap();
    std::fs::write(root.join("meta/episodes.jsonl"), "{}\n").unwrap();
    let s = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(s.contains("v2.x") && s.contains("info.json"), "{s}");
}

#[test]
fn video_feature_is_unsupported_naming_the_feature() {
    let d = tempfile::tempdir().unwrap();
    let root = written(d.path());
    set_info(&root, |v| v["features"]["observation.images.image2"]["dtype"] = "video".into());
    let s = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(s.contains("observation.images.image2") && s.contains("video") && s.contains("unsupported"), "{s}");
}

#[test]
fn missing_data_file_is_named() {
    let d = tempfile::tempdir().unwrap();
    let root = written(d.path());
    std::fs::remove_file(root.join("data/chunk-000/file-000.parquet")).unwrap();
    let s = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(s.contains("data/chunk-000/file-000.parquet") && s.contains("missing"), "{s}");
}

#[test]
fn missing_info_is_named() {
    let d = tempfile::tempdir().unwrap();
    let root = written(d.path());
    std::fs::remove_file(root.join("meta/info.json")).unwrap();
    let s = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(s.contains("meta/info.json"), "{s}");
}

#[test]
fn truncated_data_file_is_named() {
    let d = tempfile::tempdir().unwrap();
    let root = written(d.path());
    let p = root.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let s = ds.read_all().unwrap_err().to_string();
    assert!(s.contains("data/chunk-000/file-000.parquet") && s.contains("parquet"), "{s}");
}

#[test]
fn corrupt_tasks_and_episodes_are_named() {
    let d = tempfile::tempdir().unwrap();
    let root = written(d.path());
    std::fs::write(root.join("meta/tasks.parquet"), b"not parquet").unwrap();
    let s = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(s.contains("meta/tasks.parquet"), "{s}");
    let root2 = d.path().join("ds2");
    write_synthetic(&root2, config(4, 4), &[3], 5);
    set_info(&root2, |v| v["total_frames"] = 99.into());
    let s = LeRobotDataset::open(&root2).unwrap_err().to_string();
    assert!(s.contains("total_frames is 99"), "{s}");
}

fn write_parquet(path: &Path, batch: &RecordBatch) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut w = ArrowWriter::try_new(std::fs::File::create(path).unwrap(), batch.schema(), None).unwrap();
    w.write(batch).unwrap();
    w.close().unwrap();
}

/// A v3.0 dataset as another tool might write it: `list<double>` vectors, an unnamed pandas task index, no
/// routerlt columns, int32 frame_index, large-ish variations we must tolerate.
#[test]
fn foreign_v30_dataset_with_png_images_loads() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("foreign");
    let info = serde_json::json!({
        "codebase_version": "v3.0", "robot_type": "panda", "total_episodes": 2, "total_frames": 5, "total_tasks": 1,
        "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": 10,
        "splits": {"train": "0:2"}, "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null, "some_future_key": 1,
        "features": {
            "observation.images.image": {"dtype": "image", "shape": [2, 3, 3], "names": ["height", "width", "channel"]},
            "observation.state": {"dtype": "float32", "shape": [2], "names": {"motors": ["a", "b"]}},
            "action": {"dtype": "float32", "shape": [1], "names": null},
            "timestamp": {"dtype": "float32", "shape": [1], "names": null},
            "frame_index": {"dtype": "int64", "shape": [1], "names": null},
            "episode_index": {"dtype": "int64", "shape": [1], "names": null},
            "index": {"dtype": "int64", "shape": [1], "names": null},
            "task_index": {"dtype": "int64", "shape": [1], "names": null}
        }
    });
    std::fs::create_dir_all(root.join("meta")).unwrap();
    std::fs::write(root.join("meta/info.json"), info.to_string()).unwrap();
    let tasks = RecordBatch::try_from_iter([
        ("task_index", Arc::new(Int64Array::from(vec![0])) as ArrayRef),
        ("__index_level_0__", Arc::new(StringArray::from(vec!["open the drawer"])) as ArrayRef),
    ])
    .unwrap();
    write_parquet(&root.join("meta/tasks.parquet"), &tasks);
    let mut tl = ListBuilder::new(StringBuilder::new());
    for _ in 0..2 {
        tl.values().append_value("open the drawer");
        tl.append(true);
    }
    let eps = RecordBatch::try_from_iter([
        ("episode_index", Arc::new(Int64Array::from(vec![0, 1])) as ArrayRef),
        ("tasks", Arc::new(tl.finish()) as ArrayRef),
        ("length", Arc::new(Int64Array::from(vec![3, 2])) as ArrayRef),
        ("data/chunk_index", Arc::new(Int64Array::from(vec![0, 0])) as ArrayRef),
        ("data/file_index", Arc::new(Int64Array::from(vec![0, 0])) as ArrayRef),
        ("dataset_from_index", Arc::new(Int64Array::from(vec![0, 3])) as ArrayRef),
        ("dataset_to_index", Arc::new(Int64Array::from(vec![3, 5])) as ArrayRef),
    ])
    .unwrap();
    write_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"), &eps);
    let rgb: Vec<Vec<u8>> = (0..5u8).map(|i| (0..18).map(|j| i * 20 + j).collect()).collect();
    let mut bytes = BinaryBuilder::new();
    for px in &rgb {
        bytes.append_value(image::encode_png(3, 2, px).unwrap());
    }
    let img_fields =
        Fields::from(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)]);
    let img = StructArray::new(
        img_fields,
        vec![Arc::new(bytes.finish()), Arc::new(StringArray::from(vec![Some("x.png"); 5]))],
        None,
    );
    let mut st = ListBuilder::new(arrow_array::builder::Float64Builder::new());
    for i in 0..5 {
        st.values().append_slice(&[i as f64, -(i as f64)]);
        st.append(true);
    }
    let data = RecordBatch::try_new(
        Arc::new(Schema::new(vec![
            Field::new("observation.images.image", img.data_type().clone(), true),
            Field::new(
                "observation.state",
                DataType::List(Arc::new(Field::new_list_field(DataType::Float64, true))),
                true,
            ),
            Field::new("action", DataType::Float32, true),
            Field::new("timestamp", DataType::Float32, true),
            Field::new("frame_index", DataType::Int32, true),
            Field::new("episode_index", DataType::Int64, true),
            Field::new("index", DataType::Int64, true),
            Field::new("task_index", DataType::Int64, true),
        ])),
        vec![
            Arc::new(img),
            Arc::new(st.finish()),
            Arc::new(Float32Array::from(vec![0.5; 5])),
            Arc::new(Float32Array::from(vec![0.0, 0.1, 0.2, 0.0, 0.1])),
            Arc::new(arrow_array::Int32Array::from(vec![0, 1, 2, 0, 1])),
            Arc::new(Int64Array::from(vec![0, 0, 0, 1, 1])),
            Arc::new(Int64Array::from(vec![0, 1, 2, 3, 4])),
            Arc::new(Int64Array::from(vec![0; 5])),
        ],
    )
    .unwrap();
    write_parquet(&root.join("data/chunk-000/file-000.parquet"), &data);

    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.tasks(), ["open the drawer"]);
    assert_eq!(ds.info().extra["some_future_key"], 1);
    let eps = ds.read_all().unwrap();
    assert_eq!(eps[1].state, vec![3.0, -3.0, 4.0, -4.0]);
    assert_eq!(eps[1].decode_image(&ds, 0, 1).unwrap(), rgb[4]);
    assert!(eps[0].controller.is_none() && eps[0].privileged_phase.is_none());
    assert_eq!(eps[0].episode_index, 0);
    let _ = col::DONE;
}

#[test]
fn phases_are_stored_as_indices_into_the_vocabulary() {
    let mut cfg = config(4, 4);
    cfg.phase_names = vec!["approach".into(), "insertion".into()];
    let e = cfg.clone().with_phase_vocabulary(&["approach", "pickup"]).unwrap_err().to_string();
    assert!(e.contains("\"insertion\"") && e.contains("[approach, pickup]"), "{e}");
    let cfg = cfg.with_phase_vocabulary(&["approach", "pickup", "insertion"]).unwrap();
    assert_eq!(cfg.phase_map, [0, 2]);
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("ds");
    write_synthetic(&root, cfg.clone(), &[5], 1);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(
        ds.info().features[col::PRIVILEGED_PHASE].names["phases"],
        serde_json::json!(["approach", "pickup", "insertion"])
    );
    // write_synthetic records env phases None, None, 0, 1, 0.
    assert_eq!(ds.read_episode(0).unwrap().privileged_phase.unwrap(), [-1, -1, 0, 2, 0]);

    let mut w = DatasetWriter::create(d.path().join("bad"), cfg, Existing::Fail).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let o = obs(&mut rng, 0, 4, 4, "t");
    let fr = FrameRecord {
        observation: &o,
        action: &[0.0, 0.0],
        reward: 0.0,
        done: false,
        privileged_phase: Some(2),
        controller: ControllerId::GENERALIST,
    };
    let e = w.add_frame(&fr).unwrap_err().to_string();
    assert!(e.contains("privileged phase 2") && e.contains("2 phases"), "{e}");
    assert_eq!(w.pending_frames(), 0, "a refused frame is not half-buffered");
}
