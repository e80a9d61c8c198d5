#!/usr/bin/env python3
"""The summary of scripts/paper-table.sh's run: wall, CPU and peak RSS per process (from /usr/bin/time -v) and the
wall of each stage summed over the seeds (from each stage's .stage.json), as Markdown.

    python3 scripts/paper-table-summary.py ROOT
"""
import json
import re
import sys
from collections import defaultdict
from pathlib import Path


def time_v(path):
    """The fields of one /usr/bin/time -v report that the table uses."""
    fields = {}
    for line in path.read_text().splitlines():
        key, _, value = line.strip().rpartition(": ")
        fields[key] = value
    wall = fields["Elapsed (wall clock) time (h:mm:ss or m:ss)"]
    secs = 0.0
    for part in wall.split(":"):
        secs = secs * 60 + float(part)
    return {
        "wall_s": secs,
        "cpu_s": float(fields["User time (seconds)"]) + float(fields["System time (seconds)"]),
        "rss_mib": int(fields["Maximum resident set size (kbytes)"]) / 1024,
        "exit": int(fields.get("Exit status", "0")),
    }


def minutes(s):
    m, s = divmod(round(s), 60)
    return f"{m} min {s} s"


def main(root):
    root = Path(root)
    wall = float((root / "logs" / "wall_s").read_text())
    cores = int((root / "logs" / "nproc").read_text())
    rows, cpu = [], 0.0
    for t in sorted((root / "logs").glob("*.time")):
        m = re.match(r"(.+)-seed(\d+)\.time$", t.name)
        if not m:
            continue
        v = time_v(t)
        cpu += v["cpu_s"]
        rows.append((m.group(1), int(m.group(2)), v))
    print(f"# The paper table, {len(rows)} processes on {cores} cores\n")
    print(f"Wall, first start to last end: **{minutes(wall)}** ({wall:.0f} s); CPU (user + sys) {cpu:,.0f} s, "
          f"{cpu / (cores * max(wall, 1.0)):.0%} of {cores} cores × wall.\n")
    print("| task | seed | wall | CPU (user + sys) s | peak RSS MiB | exit |")
    print("|---|---|---|---|---|---|")
    for task, seed, v in sorted(rows, key=lambda r: (r[0], r[1])):
        print(f"| {task} | {seed} | {minutes(v['wall_s'])} | {v['cpu_s']:,.0f} | {v['rss_mib']:.0f} | {v['exit']} |")
    print()
    for task in sorted({r[0] for r in rows}):
        stages = defaultdict(list)
        for marker in sorted((root / task).glob("seed*/**/.stage.json")):
            m = json.loads(marker.read_text())
            stages[m["stage"]].append(m.get("wall_s", 0.0))
        total = sum(sum(v) for v in stages.values())
        print(f"## {task}: stage wall over its seeds (the seeds ran side by side, so these are contended times)\n")
        print("| stage | seeds | wall s, summed | share |")
        print("|---|---|---|---|")
        for name, walls in sorted(stages.items(), key=lambda kv: -sum(kv[1])):
            print(f"| {name} | {len(walls)} | {sum(walls):,.0f} | {sum(walls) / total:.1%} |")
        print()


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: paper-table-summary.py ROOT")
    main(sys.argv[1])
