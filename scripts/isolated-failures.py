#!/usr/bin/env python3
"""Where replayed isolated pickups fail (scripts/isolated-replay.sh; BENCHMARKS.md "Isolated pickup from replayed
handovers").

For each cell of ROOT/replay it compares the isolated episodes that picked with the same method's full episodes on
the same entry-seed scenes, then reconstructs every failed isolated episode's states with `routerlt replay` (the
VLA@10 prefix — the first T actions of VLA@10's full episode on that seed, which is the recorded rollout — followed
by the isolated trace's actions) and reports the first gripper-close command: the step after the handover, the
controller that issued it, and the TCP's offset from the item (item frame, mm) against the median of the
successful closes on the same item.

    python3 scripts/isolated-failures.py ROOT [RL seeds…]
"""
import collections
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile

ROOT = sys.argv[1] if len(sys.argv) > 1 else "runs"
SEEDS = sys.argv[2:] or ["101", "102", "103"]
B = os.environ.get("ROUTERLT", "target/release/routerlt")
E = json.load(open(f"{ROOT}/base/entries-pickup-replay.json"))


def episodes(path):
    eps = collections.defaultdict(list)
    with open(path) as f:
        for line in f:
            r = json.loads(line)
            eps[r["episode"]].append(r)
    return eps


def picked(rs):
    return any(r.get("privileged_phase") == "transport" for r in rs)


def offset(s):
    """TCP − item in the item's frame (mm) from info.state (item xyz, yaw, TCP xyz, yaw)."""
    dx, dy = s[4] - s[0], s[5] - s[1]
    c, sn = math.cos(s[3]), math.sin(s[3])
    return 1000 * (c * dx + sn * dy), 1000 * (-sn * dx + c * dy), 1000 * (s[6] - s[2])


def states(j, actions):
    with tempfile.NamedTemporaryFile("w", suffix=".jsonl", delete=False) as f:
        for a in actions:
            f.write(json.dumps(a) + "\n")
    cmd = [B, "replay", "--env", "pick-place", "--seed", str(E["seeds"][j]), "--item", E["items"][j], "--actions", f.name]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.splitlines()
    os.unlink(f.name)
    return [json.loads(line)["state"] for line in out]


def first_close(j, prefix, rs):
    """(step after the handover, controller, TCP − item offset at that observation) of the first close command."""
    c = next((i for i, r in enumerate(rs) if r["action"][6] > 0), None)
    if c is None:
        return None
    t = E["steps"][j]
    st = states(j, prefix[:t] + [r["action"] for r in rs[: c + 1]])
    # st[k] is the state after action k: the observation the close was chosen on is st[t + c - 1].
    s = st[t + c - 1]
    moved = 1000 * math.dist(st[0][:2], s[:2])
    return c, rs[c]["controller"], offset(s), moved


vla_full = episodes(f"{ROOT}/replay/base/entry-seeds/traces/vla@10-seed0.jsonl")
prefix = {j: [r["action"] for r in rs] for j, rs in vla_full.items()}
cells = [("base", "vla@10")] + [(f"D-s{s}", "oracle-rlt") for s in SEEDS]
closes = {}
report = []
for cell, m in cells:
    iso = episodes(f"{ROOT}/replay/{cell}/traces/{m}-entry-pickup-seed0.jsonl")
    full = episodes(f"{ROOT}/replay/{cell}/entry-seeds/traces/{m}-seed0.jsonl")
    fi = sorted(j for j, rs in iso.items() if not picked(rs))
    ff = sorted(j for j, rs in full.items() if not picked(rs))
    print(f"{cell} {m}: isolated picked {60 - len(fi)}/60, full episodes on the same scenes {60 - len(ff)}/60; "
          f"failed isolated {fi}, failed full {ff}")
    for j, rs in iso.items():
        fc = first_close(j, prefix[j], rs) if not picked(rs) or cell == "base" else None
        if picked(rs) and fc:
            closes.setdefault(E["items"][j], []).append(fc[2])
        if not picked(rs):
            report.append((cell, j, fc, rs))
ref = {it: tuple(statistics.median(o[k] for o in v) for k in range(3)) for it, v in closes.items()}
lateral = statistics.median(math.hypot(o[0], o[1]) for v in closes.values() for o in v)
print("\nmedian TCP − item at VLA@10's successful closes (mm, item frame):",
      {it: tuple(round(x, 1) for x in r) for it, r in ref.items()}, f"; median off-axis distance {lateral:.1f} mm")
for cell, j, fc, rs in report:
    owners = collections.Counter(r["controller"] for r in rs)
    left = next((r["t"] for r in rs if r.get("privileged_phase") != "pickup"), None)
    if fc is None:
        print(f"{cell} ep {j:2} {E['items'][j]:17}: never closed in {len(rs)} steps; owners {dict(owners)}")
        continue
    c, ctrl, (x, y, z), moved = fc
    dz = z - ref[E["items"][j]][2]
    print(f"{cell} ep {j:2} {E['items'][j]:17}: first close at +{c:3} by controller {ctrl}, TCP − item "
          f"x {x:6.1f} y {y:6.1f} z {z:5.1f} mm (off axis {math.hypot(x, y):4.1f}, {dz:+5.1f} above VLA@10's "
          f"successful closes); item moved {moved:4.1f} mm; left pickup at +{left}; owners {dict(owners)}")
