"""LeRobotDataset v3.0 compatibility of datasets written by routerlt, checked from outside Rust with pyarrow.

The checks mirror what lerobot's loader (lerobot/datasets/lerobot_dataset.py, utils.py) relies on: info.json
fields and path templates, one parquet column per non-video feature with the HF `datasets` types, the episodes
table's index ranges against the data files, timestamps in sync with fps, tasks.parquet, stats.json.

Beyond reading: LeRobot must be able to *extend* our datasets. When it appends an episode it writes its own
`meta/episodes` file, and `datasets.Dataset.from_parquet` (how LeRobot loads that table) casts every file to the
first file's schema, so each of our per-episode statistics must have the arrow type and nesting LeRobot's writer
gives it (crates/routerlt-data/tests/data/lerobot-episodes-reference.json, recorded from LeRobot itself by
scripts/lerobot-episodes-reference.py). And LeRobot merges only datasets with equal fps, robot_type and features,
so a pick-place and a cable dataset must agree on all three.

Dataset under test: $ROUTERLT_DATASET if set, else one written now by `$ROUTERLT_BIN demos` (default
target/debug/routerlt, build it first with `cargo build -p routerlt`). The merge test always writes a cable
dataset with the binary.
"""

import glob
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

REPO = Path(__file__).resolve().parents[2]
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                    "task_index": "int64"}
ARROW_OF_DTYPE = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}


REFERENCE = REPO / "crates" / "routerlt-data" / "tests" / "data" / "lerobot-episodes-reference.json"


def demos(tmp_path_factory, task: str, episodes: int) -> Path:
    binary = Path(os.environ.get("ROUTERLT_BIN", REPO / "target" / "debug" / "routerlt"))
    assert binary.exists(), f"{binary} not found: build it with `cargo build -p routerlt` or set ROUTERLT_BIN"
    out = tmp_path_factory.mktemp("ds") / task
    subprocess.run([str(binary), "demos", "--task", task, "--episodes", str(episodes), "--seed", "7",
                    "--image-size", "32", "--quiet", "--out", str(out)], check=True)
    return out


@pytest.fixture(scope="session")
def root(tmp_path_factory) -> Path:
    if os.environ.get("ROUTERLT_DATASET"):
        return Path(os.environ["ROUTERLT_DATASET"])
    return demos(tmp_path_factory, "pick-place", 3)


@pytest.fixture(scope="session")
def cable_root(tmp_path_factory) -> Path:
    return demos(tmp_path_factory, "cable-insertion", 2)


@pytest.fixture(scope="session")
def info(root):
    return json.loads((root / "meta" / "info.json").read_text())


@pytest.fixture(scope="session")
def episodes(root):
    paths = sorted(glob.glob(str(root / "meta" / "episodes" / "*" / "*.parquet")))
    assert paths, "no meta/episodes/chunk-*/file-*.parquet"
    return pa.concat_tables([pq.read_table(p) for p in paths])


def data_file(root, info, chunk, file):
    return root / info["data_path"].format(chunk_index=chunk, file_index=file)


def test_info_fields(info):
    assert info["codebase_version"] == "v3.0"
    for key, typ in [("fps", int), ("total_episodes", int), ("total_frames", int), ("total_tasks", int),
                     ("chunks_size", int), ("data_files_size_in_mb", (int, float)), ("features", dict),
                     ("splits", dict), ("data_path", str)]:
        assert isinstance(info[key], typ), key
    assert info["fps"] > 0 and info["chunks_size"] == 1000 and info["data_files_size_in_mb"] == 100
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    assert info["splits"]["train"] == f"0:{info['total_episodes']}"
    for name, dtype in DEFAULT_FEATURES.items():
        assert info["features"][name]["dtype"] == dtype and info["features"][name]["shape"] == [1]
    for name, ft in info["features"].items():
        assert "/" not in name, name
        assert set(ft) >= {"dtype", "shape", "names"}, name
        assert ft["dtype"] != "video"
        assert isinstance(ft["shape"], list) and all(isinstance(d, int) and d > 0 for d in ft["shape"]), name
    for cam in ("observation.images.image", "observation.images.image2"):
        ft = info["features"][cam]
        assert ft["dtype"] == "image" and len(ft["shape"]) == 3 and ft["shape"][2] == 3
        assert ft["names"] == ["height", "width", "channels"]
    for name in ("observation.state", "action"):
        assert info["features"][name]["dtype"] == "float32" and len(info["features"][name]["shape"]) == 1
    for name in ("privileged_phase", "controller", "next.reward", "next.done"):
        assert name in info["features"], name


def test_data_columns_and_dtypes(root, info):
    paths = sorted(glob.glob(str(root / "data" / "*" / "*.parquet")))
    assert paths, "no data/chunk-*/file-*.parquet"
    total = 0
    for p in paths:
        schema = pq.read_schema(p)
        features = {k: v for k, v in info["features"].items() if v["dtype"] != "video"}
        assert set(schema.names) == set(features), p
        for name, ft in features.items():
            t = schema.field(name).type
            if ft["dtype"] == "image":
                assert pa.types.is_struct(t), (name, t)
                assert t.field("bytes").type == pa.binary() and t.field("path").type == pa.string(), (name, t)
            elif ft["shape"] == [1]:
                assert t == ARROW_OF_DTYPE[ft["dtype"]], (name, t)
            else:
                assert pa.types.is_fixed_size_list(t) or pa.types.is_list(t), (name, t)
                assert t.value_type == ARROW_OF_DTYPE[ft["dtype"]], (name, t)
                if pa.types.is_fixed_size_list(t):
                    assert t.list_size == ft["shape"][0], name
        hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
        assert hf["observation.images.image"] == {"_type": "Image"}
        assert hf["observation.state"]["length"] == info["features"]["observation.state"]["shape"][0]
        total += pq.read_metadata(p).num_rows
    assert total == info["total_frames"]


def test_episode_ranges_and_frame_counts(root, info, episodes):
    ep = episodes.to_pydict()
    n = info["total_episodes"]
    assert ep["episode_index"] == list(range(n))
    assert sum(ep["length"]) == info["total_frames"]
    for col in ("tasks", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index"):
        assert col in ep, col
    assert ep["dataset_from_index"][0] == 0
    for i in range(n):
        lo, hi, length = ep["dataset_from_index"][i], ep["dataset_to_index"][i], ep["length"][i]
        assert hi - lo == length > 0
        if i:
            assert lo == ep["dataset_to_index"][i - 1]
        path = data_file(root, info, ep["data/chunk_index"][i], ep["data/file_index"][i])
        t = pq.read_table(path, columns=["episode_index", "frame_index", "index", "timestamp", "task_index"])
        d = t.filter(pa.compute.equal(t["episode_index"], i)).to_pydict()
        assert len(d["index"]) == length, (i, path)
        assert d["index"] == list(range(lo, hi))
        assert d["frame_index"] == list(range(length))
        # lerobot's check_timestamps_sync: consecutive timestamps 1/fps apart within 1e-4 s.
        for a, b in zip(d["timestamp"], d["timestamp"][1:]):
            assert abs((b - a) - 1.0 / info["fps"]) < 1e-4
        assert d["timestamp"][0] == 0.0
        assert all(0 <= k < info["total_tasks"] for k in d["task_index"])
        assert len(ep["tasks"][i]) >= 1


def test_images_are_png_of_declared_size(root, info, episodes):
    ep = episodes.to_pydict()
    path = data_file(root, info, ep["data/chunk_index"][0], ep["data/file_index"][0])
    t = pq.read_table(path, columns=["observation.images.image", "observation.images.image2"]).slice(0, 3)
    for cam in t.column_names:
        h, w, _ = info["features"][cam]["shape"]
        for cell in t[cam].to_pylist():
            png = cell["bytes"]
            assert png[:8] == b"\x89PNG\r\n\x1a\n"
            width, height, depth, color = struct.unpack(">IIBB", png[16:26])
            assert (width, height, depth, color) == (w, h, 8, 2), cam  # 8-bit RGB


def test_tasks_table(root, info):
    t = pq.read_table(root / "meta" / "tasks.parquet").to_pydict()
    assert sorted(t["task_index"]) == list(range(info["total_tasks"]))
    assert all(isinstance(s, str) and s for s in t["task"])
    meta = json.loads(pq.read_schema(root / "meta" / "tasks.parquet").metadata[b"pandas"])
    assert meta["index_columns"] == ["task"], "pd.read_parquet must restore the task string as the index"


def test_tasks_table_with_pandas(root, info):
    pd = pytest.importorskip("pandas")
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert tasks.index.name == "task"
    assert list(tasks["task_index"]) == list(range(info["total_tasks"]))


def test_stats(root, info, episodes):
    stats = json.loads((root / "meta" / "stats.json").read_text())
    for name, ft in info["features"].items():
        s = stats[name]
        assert set(s) >= {"min", "max", "mean", "std", "count", "q01", "q50", "q99"}, name
        assert s["count"] == [info["total_frames"]], name
        if ft["dtype"] == "image":
            assert [len(s["mean"]), len(s["mean"][0]), len(s["mean"][0][0])] == [3, 1, 1]
            assert all(0.0 <= v[0][0] <= 1.0 for v in s["mean"])
        else:
            assert len(s["mean"]) == ft["shape"][0], name
            assert all(lo <= hi for lo, hi in zip(s["min"], s["max"])), name
    assert "stats/action/mean" in episodes.column_names
    assert "stats/observation.images.image/std" in episodes.column_names


def test_hf_datasets_loads_images_as_pil(root, info):
    """lerobot loads data files with `datasets.Dataset.from_parquet`: the schema's `huggingface` metadata must make
    the image columns `Image()` features that decode to RGB images of the declared size."""
    datasets = pytest.importorskip("datasets")
    pytest.importorskip("PIL")
    ds = datasets.Dataset.from_parquet(sorted(glob.glob(str(root / "data" / "*" / "*.parquet"))))
    assert isinstance(ds.features["observation.images.image"], datasets.Image)
    row = ds[0]
    h, w, _ = info["features"]["observation.images.image"]["shape"]
    img = row["observation.images.image"]
    assert img.size == (w, h) and img.mode == "RGB"
    assert len(row["observation.state"]) == info["features"]["observation.state"]["shape"][0]


def episodes_files(root):
    return sorted(glob.glob(str(root / "meta" / "episodes" / "*" / "*.parquet")))


def nesting(value):
    shape = []
    while isinstance(value, list):
        shape.append(len(value))
        value = value[0] if value else None
    return shape


def test_episode_stats_have_lerobots_types_and_shapes(root, info, episodes):
    """Every column of LeRobot's own episodes table for these features, field by field: same arrow type, same
    nesting of a row's value (image statistics (3, 1, 1), min/max of int64 features int64, of bool ones bool)."""
    ref = json.loads(REFERENCE.read_text())
    assert {k: (v["dtype"], v["shape"]) for k, v in info["features"].items()} == \
        {k: (v["dtype"], v["shape"]) for k, v in ref["features"].items()}, "the reference was made for other features"
    row = episodes.slice(0, 1).to_pylist()[0]
    bad = []
    for name, want in ref["columns"].items():
        if name not in episodes.column_names:
            bad.append(f"{name}: missing")
            continue
        got = str(episodes.schema.field(name).type)
        if got != want["type"]:
            bad.append(f"{name}: {got}, LeRobot writes {want['type']}")
        if want["shape"] is not None and nesting(row[name]) != want["shape"]:
            bad.append(f"{name}: shape {nesting(row[name])}, LeRobot writes {want['shape']}")
    assert not bad, "\n".join(bad)
    assert set(episodes.column_names) - set(ref["columns"]) == {"success"}


def lerobot_episode_stats(info, n, rng):
    """An episode's statistics computed as LeRobot's compute_episode_stats computes them: numpy reductions over
    the frames, which keep the feature's dtype for min/max; images per channel with keepdims, scaled to [0, 1],
    shape (3, 1, 1); count an int64 array of one."""
    stats = {}
    for name, ft in info["features"].items():
        shape = ft["shape"]
        if ft["dtype"] in ("image", "video"):
            h, w, c = shape
            frames = rng.integers(0, 256, size=(n, c, h, w), dtype=np.uint8)
            s = {"min": np.min(frames, axis=(0, 2, 3), keepdims=True),
                 "max": np.max(frames, axis=(0, 2, 3), keepdims=True),
                 "mean": np.mean(frames, axis=(0, 2, 3), keepdims=True),
                 "std": np.std(frames, axis=(0, 2, 3), keepdims=True)}
            for q in ("q01", "q10", "q50", "q90", "q99"):
                s[q] = np.quantile(frames, int(q[1:]) / 100, axis=(0, 2, 3), keepdims=True)
            s = {k: np.squeeze(v / 255.0, axis=0) for k, v in s.items()}
        else:
            if ft["dtype"] == "bool":
                frames = rng.integers(0, 2, size=(n, *shape)).astype(bool)
            elif ft["dtype"] == "int64":
                frames = rng.integers(0, 5, size=(n, *shape)).astype(np.int64)
            else:
                frames = rng.standard_normal((n, *shape)).astype(ft["dtype"])
            s = {"min": np.min(frames, axis=0), "max": np.max(frames, axis=0),
                 "mean": np.mean(frames, axis=0, dtype=np.float64), "std": np.std(frames, axis=0, dtype=np.float64)}
            for q in ("q01", "q10", "q50", "q90", "q99"):
                s[q] = np.quantile(frames.astype(np.float64), int(q[1:]) / 100, axis=0)
        s["count"] = np.array([n])
        stats[name] = s
    return stats


def append_lerobot_episode(root, info, ep):
    """Append one episode's row as LeRobot's writer does when it resumes recording into an existing dataset: a
    new file meta/episodes/chunk-000/file-001.parquet, written from a dict of `.tolist()`-ed numpy values with
    `pa.Table.from_pydict` and a snappy `pq.ParquetWriter` (lerobot 0.4.4, LeRobotDatasetMetadata)."""
    last = ep.slice(len(ep) - 1).to_pylist()[0]
    n = 5
    row = {"episode_index": last["episode_index"] + 1, "tasks": ["a task LeRobot recorded"], "length": n,
           "data/chunk_index": 0, "data/file_index": 1,
           "dataset_from_index": last["dataset_to_index"], "dataset_to_index": last["dataset_to_index"] + n}
    for feature, s in lerobot_episode_stats(info, n, np.random.default_rng(0)).items():
        for stat, v in s.items():
            row[f"stats/{feature}/{stat}"] = v
    row["meta/episodes/chunk_index"] = 0
    row["meta/episodes/file_index"] = 1
    table = pa.Table.from_pydict({k: [v.tolist() if isinstance(v, np.ndarray) else v] for k, v in row.items()})
    path = root / "meta" / "episodes" / "chunk-000" / "file-001.parquet"
    with pq.ParquetWriter(path, schema=table.schema, compression="snappy", use_dictionary=True) as w:
        w.write_table(table)
    return row


def test_an_episode_lerobot_appends_loads_with_ours(root, info, episodes, tmp_path):
    datasets = pytest.importorskip("datasets")
    ds_root = tmp_path / "extended"
    shutil.copytree(root / "meta", ds_root / "meta")
    row = append_lerobot_episode(ds_root, info, episodes)
    # As LeRobot's load_nested_dataset reads meta/episodes: every file, one schema (the first file's).
    loaded = datasets.Dataset.from_parquet(episodes_files(ds_root))
    assert len(loaded) == info["total_episodes"] + 1
    new = loaded[len(loaded) - 1]
    assert new["episode_index"] == row["episode_index"] and new["success"] is None
    assert np.allclose(new["stats/observation.images.image/mean"], row["stats/observation.images.image/mean"])
    assert nesting(new["stats/observation.images.image/mean"]) == [3, 1, 1]
    assert new["stats/index/min"] == row["stats/index/min"].tolist()
    # What LeRobot itself selects after loading (lerobot.datasets.utils.load_episodes).
    loaded.select_columns([k for k in loaded.features if not k.startswith("stats/")])


def test_the_append_check_catches_flat_image_stats(root, info, episodes, tmp_path):
    """The check above fails on the layout issue #25 found (flat per-channel image statistics), so it can fail."""
    datasets = pytest.importorskip("datasets")
    ds_root = tmp_path / "flat"
    shutil.copytree(root / "meta", ds_root / "meta")
    flat = episodes
    for i, name in enumerate(episodes.column_names):
        if name.startswith("stats/observation.images.") and not name.endswith("/count"):
            values = [[c[0][0] for c in v] for v in episodes[name].to_pylist()]
            flat = flat.set_column(i, name, pa.array(values, pa.list_(pa.float64())))
    pq.write_table(flat, episodes_files(ds_root)[0])
    append_lerobot_episode(ds_root, info, episodes)
    with pytest.raises(Exception) as caught:
        datasets.Dataset.from_parquet(episodes_files(ds_root))
    # `datasets` wraps the cast error ("An error occurred while generating the dataset"); the cause names it.
    chain, e = [], caught.value
    while e is not None:
        chain.append(str(e))
        e = e.__cause__ or e.__context__
    assert any("Couldn't cast" in m for m in chain), chain


def test_pick_place_and_cable_metadata_merge(root, cable_root):
    """What LeRobot's aggregate_datasets checks and does with the metadata of the datasets it merges
    (validate_all_metadata: equal fps, robot_type, features; then one episodes table and pooled stats)."""
    datasets = pytest.importorskip("datasets")
    a, b = (json.loads((r / "meta" / "info.json").read_text()) for r in (root, cable_root))
    assert a["robot_type"] == b["robot_type"] == "routerlt-gripper"
    assert a["fps"] == b["fps"]
    assert a["features"] == b["features"]
    phases = a["features"]["privileged_phase"]["names"]["phases"]
    assert phases == ["approach", "pickup", "transport", "place", "insertion", "retract"]
    # Each task stores only its own phases: pick-place never insertion/retract, cable never place.
    for r, absent in ((root, {"insertion", "retract"}), (cable_root, {"place"})):
        used = set()
        for p in sorted(glob.glob(str(r / "data" / "*" / "*.parquet"))):
            used |= set(pq.read_table(p, columns=["privileged_phase"])["privileged_phase"].to_pylist())
        assert not {phases[i] for i in used if i >= 0} & absent, (r, used)
    merged = datasets.Dataset.from_parquet(episodes_files(root) + episodes_files(cable_root))
    assert len(merged) == a["total_episodes"] + b["total_episodes"]
    sa, sb = (json.loads((r / "meta" / "stats.json").read_text()) for r in (root, cable_root))
    assert sa.keys() == sb.keys()
    for feature in sa:
        for stat in sa[feature]:
            assert np.shape(sa[feature][stat]) == np.shape(sb[feature][stat]), (feature, stat)
            assert np.asarray(sa[feature][stat]).dtype == np.asarray(sb[feature][stat]).dtype, (feature, stat)
    tasks = [pq.read_table(r / "meta" / "tasks.parquet").to_pydict()["task"] for r in (root, cable_root)]
    assert not set(tasks[0]) & set(tasks[1]), "the two tasks' instructions stay distinct after the merge"
