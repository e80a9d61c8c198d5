"""LeRobotDataset v3.0 compatibility of datasets written by routerlt, checked from outside Rust with pyarrow.

The checks mirror what lerobot's loader (lerobot/datasets/lerobot_dataset.py, utils.py) relies on: info.json
fields and path templates, one parquet column per non-video feature with the HF `datasets` types, the episodes
table's index ranges against the data files, timestamps in sync with fps, tasks.parquet, stats.json.

Dataset under test: $ROUTERLT_DATASET if set, else one written now by `$ROUTERLT_BIN demos` (default
target/debug/routerlt, build it first with `cargo build -p routerlt`).
"""

import glob
import json
import os
import struct
import subprocess
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

REPO = Path(__file__).resolve().parents[2]
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                    "task_index": "int64"}
ARROW_OF_DTYPE = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}


@pytest.fixture(scope="session")
def root(tmp_path_factory) -> Path:
    if os.environ.get("ROUTERLT_DATASET"):
        return Path(os.environ["ROUTERLT_DATASET"])
    binary = Path(os.environ.get("ROUTERLT_BIN", REPO / "target" / "debug" / "routerlt"))
    assert binary.exists(), f"{binary} not found: build it with `cargo build -p routerlt` or set ROUTERLT_BIN"
    out = tmp_path_factory.mktemp("ds") / "demos"
    subprocess.run([str(binary), "demos", "--task", "pick-place", "--episodes", "3", "--seed", "7",
                    "--image-size", "32", "--quiet", "--out", str(out)], check=True)
    return out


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
