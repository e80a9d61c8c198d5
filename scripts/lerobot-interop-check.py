#!/usr/bin/env python3
"""Use routerlt datasets as a LeRobot user would, with LeRobot itself (needs lerobot and torch; CI does not run
it — python/tests/test_lerobot_compat.py checks the same formats with pyarrow/datasets only).

    python scripts/lerobot-interop-check.py PICK_PLACE CABLE WORK

PICK_PLACE and CABLE are datasets written by `routerlt demos --task pick-place|cable-insertion`; WORK is an empty
folder for the copies this changes. Checks, each printed with its outcome:

1. load with `LeRobotDataset` and get action chunks with `delta_timestamps` (padding flagged past the end);
2. extend: append an episode to a copy of PICK_PLACE with `add_frame` / `save_episode` / `finalize`, reload;
3. merge PICK_PLACE and CABLE with `aggregate_datasets`, reload.
"""

import shutil
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
from lerobot.datasets.aggregate import aggregate_datasets
from lerobot.datasets.lerobot_dataset import LeRobotDataset

DEFAULT = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def frame(features, rng):
    out = {}
    for name, ft in features.items():
        if name in DEFAULT:
            continue
        shape, dtype = tuple(ft["shape"]), ft["dtype"]
        if dtype == "image":
            out[name] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        elif dtype == "bool":
            out[name] = np.zeros(shape, dtype=bool)
        elif dtype == "int64":
            out[name] = np.zeros(shape, dtype=np.int64)
        else:
            out[name] = rng.uniform(-1, 1, size=shape).astype(dtype)
    return out


def main():
    pick, cable, work = (Path(p) for p in sys.argv[1:4])
    print("versions:", {p: version(p) for p in ("lerobot", "torch", "datasets", "pyarrow")})

    fps = LeRobotDataset("local/pick-place", root=pick).fps
    chunk = 10
    ds = LeRobotDataset("local/pick-place", root=pick,
                        delta_timestamps={"action": [t / fps for t in range(chunk)]})
    item = ds[0]
    last = ds[ds.meta.episodes["dataset_to_index"][0] - 1]
    print(f"1. load: {ds.num_episodes} episodes, {ds.num_frames} frames; image {tuple(item['observation.images.image'].shape)} "
          f"{item['observation.images.image'].dtype}; action chunk {tuple(item['action'].shape)}; "
          f"padded steps at the episode's last frame: {int(last['action_is_pad'].sum())} of {chunk}")
    assert item["action"].shape == (chunk, 7) and not item["action_is_pad"].any()
    assert int(last["action_is_pad"].sum()) == chunk - 1

    ext = work / "extended"
    shutil.copytree(pick, ext)
    ds = LeRobotDataset("local/extended", root=ext)
    n = ds.num_episodes
    rng = np.random.default_rng(0)
    for _ in range(5):
        ds.add_frame({**frame(ds.features, rng), "task": "an episode LeRobot recorded"})
    ds.save_episode()
    ds.finalize()
    again = LeRobotDataset("local/extended", root=ext)
    print(f"2. extend: {n} -> {again.num_episodes} episodes; the appended episode's last frame loads: "
          f"{tuple(again[len(again) - 1]['action'].shape)}")
    assert again.num_episodes == n + 1

    merged = work / "merged"
    aggregate_datasets(repo_ids=["local/pick-place", "local/cable"], aggr_repo_id="local/merged",
                       roots=[pick, cable], aggr_root=merged)
    m = LeRobotDataset("local/merged", root=merged)
    a, b = (LeRobotDataset(r, root=p) for r, p in (("local/pick-place", pick), ("local/cable", cable)))
    print(f"3. merge: {a.num_episodes} + {b.num_episodes} -> {m.num_episodes} episodes, {m.meta.total_tasks} tasks, "
          f"robot_type {m.meta.robot_type}; last frame loads: {tuple(m[len(m) - 1]['action'].shape)}")
    assert m.num_episodes == a.num_episodes + b.num_episodes
    print("ok")


if __name__ == "__main__":
    main()
