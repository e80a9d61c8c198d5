#!/usr/bin/env python3
"""Aggregate the specialist design-table cells (scripts/specialist-design-table.sh) into markdown.

Each cell RUN/<variant>-s<seed>/ holds report.json (oracle-rlt on the 60 held-out episodes and
oracle-rlt-entry-pickup from the recorded entries), specialist-pickup/selection.json (validation points) and
train.time. The baselines (vla@10, vla@10-entry-pickup) are read from RUN/../base/report.json.
"""
import json, math, os, re, statistics, sys

root = sys.argv[1] if len(sys.argv) > 1 else "runs/design"
base = os.path.join(os.path.dirname(root.rstrip("/")), "base", "report.json")


def wilson(k, n, z=1.959964):
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (100 * (c - h), 100 * (c + h))


def rows_of(report):
    r = json.load(open(report))
    return {m["method"]: m for m in r["methods"] + r.get("isolated", [])}


def pct(m, stage):
    k = m["successes"] if stage == "success" else m["stage_successes"][stage]
    return 100.0 * k / m["episodes"], k, m["episodes"]


def ms(xs):
    if not xs:
        return "–"
    if len(xs) == 1:
        return f"{xs[0]:.1f}"
    return f"{statistics.mean(xs):.1f} ± {statistics.stdev(xs):.1f}"


cells = {}
for d in sorted(os.listdir(root)):
    m = re.fullmatch(r"(.+)-s(\d+)", d)
    p = os.path.join(root, d)
    if not m or not os.path.exists(os.path.join(p, "report.json")):
        continue
    rep = rows_of(os.path.join(p, "report.json"))
    if "oracle-rlt" not in rep or "oracle-rlt-entry-pickup" not in rep:
        continue
    sel = json.load(open(os.path.join(p, "specialist-pickup", "selection.json")))
    ch = sel.get("chosen") or {}
    wall = open(os.path.join(p, "train.time")).read().split()[0] if os.path.exists(os.path.join(p, "train.time")) else "nan"
    cells.setdefault(m.group(1), []).append(
        dict(
            seed=int(m.group(2)),
            val=100.0 * ch.get("successes", math.nan) / max(ch.get("episodes", 1), 1),
            iso=pct(rep["oracle-rlt-entry-pickup"], "pickup"),
            full=pct(rep["oracle-rlt"], "success"),
            pick=pct(rep["oracle-rlt"], "pickup"),
            wall=float(wall) / 60,
        )
    )

print("| variant | RL seed | validation (deployed point) | isolated pickup % [Wilson 95 %] | oracle-RLT full % | oracle-RLT pickup % | train wall (min) |")
print("|---|---|---|---|---|---|---|")
if os.path.exists(base):
    b = rows_of(base)
    iso, full, pick = pct(b["vla@10-entry-pickup"], "pickup"), pct(b["vla@10"], "success"), pct(b["vla@10"], "pickup")
    lo, hi = wilson(iso[1], iso[2])
    print(f"| VLA@10 (generalist) | – | – | {iso[0]:.1f} [{lo:.1f}, {hi:.1f}] | {full[0]:.1f} | {pick[0]:.1f} | – |")
for v, cs in cells.items():
    for c in sorted(cs, key=lambda c: c["seed"]):
        lo, hi = wilson(c["iso"][1], c["iso"][2])
        print(f"| {v} | {c['seed']} | {c['val']:.0f} | {c['iso'][0]:.1f} [{lo:.1f}, {hi:.1f}] | {c['full'][0]:.1f} | {c['pick'][0]:.1f} | {c['wall']:.1f} |")
print()
print("| variant | seeds | validation | isolated pickup % | oracle-RLT full % | oracle-RLT pickup % |")
print("|---|---|---|---|---|---|")
for v, cs in cells.items():
    print(f"| {v} | {len(cs)} | {ms([c['val'] for c in cs])} | {ms([c['iso'][0] for c in cs])} | {ms([c['full'][0] for c in cs])} | {ms([c['pick'][0] for c in cs])} |")

rl = []
for v, cs in cells.items():
    for c in sorted(cs, key=lambda c: c["seed"]):
        rep = rows_of(os.path.join(root, f"{v}-s{c['seed']}", "report.json"))
        if "routerlt" in rep:
            rl.append((v, c["seed"], pct(rep["routerlt"], "success")[0], pct(rep["routerlt"], "pickup")[0], c["full"][0], c["pick"][0]))
if rl:
    print()
    print("| variant | RL seed | RouteRLT full % | RouteRLT pickup % | oracle-RLT full % | oracle-RLT pickup % |")
    print("|---|---|---|---|---|---|")
    for r in rl:
        print(f"| {r[0]} | {r[1]} | {r[2]:.1f} | {r[3]:.1f} | {r[4]:.1f} | {r[5]:.1f} |")
