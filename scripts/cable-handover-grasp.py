#!/usr/bin/env python3
"""Cable insertion from the generalist's own handovers, split by where the gripper holds the connector
(BENCHMARKS.md §4, "Isolated insertion from replayed handovers").

Reads one seed folder of `routerlt reproduce --task cable-insertion`: the recorded insertion entries
(`entries-<protocol>-insertion/entries.json`: the TCP's offset from the connector in the connector's frame at each
handover) and the traces of the two replayed isolated evaluations (`traces/<method>-entry-insertion@<protocol>-
seed<S>.jsonl`). For each method it counts task successes per band of |y|, the grasp's offset along the housing's
long axis (the expert grasps the housing at its centre, y ≈ 0).

    python3 scripts/cable-handover-grasp.py RUN/seed<S> [protocol (default operator-aligned)]
"""
import collections
import json
import pathlib
import sys

SEED_DIR = pathlib.Path(sys.argv[1])
PROTOCOL = sys.argv[2] if len(sys.argv) > 2 else "operator-aligned"
SEED = SEED_DIR.name.removeprefix("seed")
BANDS = [(0.0, 5.0), (5.0, 9.0), (9.0, float("inf"))]


def successes(trace):
    """Episode index → whether any step of it got the task-success reward."""
    out = collections.defaultdict(bool)
    with open(trace) as f:
        for line in f:
            v = json.loads(line)
            out[v["episode"]] |= v["reward"] > 0
    return out


entries = json.loads((SEED_DIR / f"entries-{PROTOCOL}-insertion" / "entries.json").read_text())
offsets = entries["offsets"]
print(f"{SEED_DIR}: {len(offsets)} insertion handovers of VLA@10 ({entries['episodes']} entry episodes), {PROTOCOL}")
header = "| method | " + " | ".join(f"|y| in [{lo:g}, {hi:g}) mm" for lo, hi in BANDS) + " | all |"
print(header)
print("|---" * (len(BANDS) + 2) + "|")
for method in ["vla@10", "oracle-rlt"]:
    trace = SEED_DIR / "traces" / f"{method}-entry-insertion@{PROTOCOL}-seed{SEED}.jsonl"
    s = successes(trace)
    cells = []
    for lo, hi in BANDS:
        idx = [j for j, o in enumerate(offsets) if lo <= abs(o[1]) * 1000 < hi]
        cells.append(f"{sum(s[j] for j in idx)}/{len(idx)}")
    print(f"| {method} | " + " | ".join(cells) + f" | {sum(s[j] for j in range(len(offsets)))}/{len(offsets)} |")
