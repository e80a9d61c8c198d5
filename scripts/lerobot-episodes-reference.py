#!/usr/bin/env python3
"""Record what LeRobot's own writer puts in `meta/episodes` for routerlt's features: the reference that
python/tests/data/lerobot_episodes_reference.json holds and the tests compare our writer against, field by field.

Needs lerobot (and so torch); CI does not run it. Usage:

    python scripts/lerobot-episodes-reference.py DATASET OUT.json

DATASET is a dataset written by `routerlt demos` (only its meta/info.json is read: the same features, dtypes and
shapes are declared to `LeRobotDataset.create`). Two episodes of random frames are recorded with `add_frame` /
`save_episode` / `finalize`, and the episodes table's arrow schema is written to OUT.json together with each
stats column's nesting (the shape of one row's value) and the versions that produced it. It is done twice:
with the cameras as `image` features (`columns`, what routerlt writes) and as `video` features (`video_columns`,
LeRobot encodes them to mp4), whose statistics LeRobot stores in the same shape.
"""

import json
import sys
import tempfile
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.lerobot_dataset import LeRobotDataset

# LeRobot adds these itself.
DEFAULT = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def shape_of(v):
    shape = []
    while isinstance(v, list):
        shape.append(len(v))
        v = v[0] if v else None
    return shape


def frame(features, rng):
    out = {}
    for name, ft in features.items():
        shape, dtype = tuple(ft["shape"]), ft["dtype"]
        if dtype in ("image", "video"):
            out[name] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        elif dtype == "bool":
            out[name] = rng.integers(0, 2, size=shape).astype(bool)
        elif dtype == "int64":
            out[name] = rng.integers(0, 5, size=shape).astype(np.int64)
        else:
            out[name] = rng.standard_normal(shape).astype(dtype)
    return out


def record(info, videos, rng):
    """The episodes table's columns when LeRobot records two episodes of `info`'s features."""
    # LeRobot compares shapes as tuples (its load_info converts them the same way).
    features = {k: {**v, "shape": tuple(v["shape"])} for k, v in info["features"].items() if k not in DEFAULT}
    if videos:
        for ft in features.values():
            if ft["dtype"] == "image":
                ft["dtype"] = "video"
    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "ref"
        ds = LeRobotDataset.create(repo_id="local/ref", fps=info["fps"], features=features, root=root,
                                   robot_type=info.get("robot_type"), use_videos=videos)
        for _ in range(2):
            for _ in range(6):
                ds.add_frame({**frame(features, rng), "task": "a task"})
            ds.save_episode()
        ds.finalize()
        paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
        table = pq.read_table(paths[0])
        row = table.slice(0, 1).to_pylist()[0]
        return {f.name: {"type": str(f.type), "shape": shape_of(row[f.name]) if f.name.startswith("stats/")
                         else None} for f in table.schema}


def main():
    src, out = Path(sys.argv[1]), Path(sys.argv[2])
    info = json.loads((src / "meta" / "info.json").read_text())
    rng = np.random.default_rng(0)
    ref = {
        "generated_by": "scripts/lerobot-episodes-reference.py",
        "versions": {p: version(p) for p in ("lerobot", "datasets", "pyarrow", "numpy", "torch")},
        "features": {k: {"dtype": v["dtype"], "shape": v["shape"]} for k, v in info["features"].items()},
        "columns": record(info, False, rng),
        "video_columns": record(info, True, rng),
    }
    out.write_text(json.dumps(ref, indent=1, sort_keys=True) + "\n")
    print(f"{out}: {len(ref['columns'])} columns, {len(ref['video_columns'])} with videos")


if __name__ == "__main__":
    main()
