#!/usr/bin/env bash
# Behaviour check for a refactoring: the tiny reproduction of two binaries gives the same report.json (timing
# fields apart) and the same stage keys. Usage: scripts/same-tiny-report.sh OLD_BINARY NEW_BINARY [WORKDIR]
# (e.g. build main's parent into /tmp/old-routerlt first). Exits 1 and prints the first differences otherwise.
set -euo pipefail
old="$1" new="$2" work="${3:-$(mktemp -d)}"
mkdir -p "$work"
for side in old new; do
    bin="${!side}"
    "$bin" reproduce --profile tiny --seeds 1 --run "$work/$side" > "$work/$side.log" 2>&1
done
python3 - "$work" <<'PY'
import json, sys, pathlib, difflib
work = pathlib.Path(sys.argv[1])
TIMING = ("wall", "seconds", "timing", "elapsed", "rss", "_s")
def strip(o):
    if isinstance(o, dict):
        return {k: strip(v) for k, v in o.items() if not any(t in k for t in TIMING)}
    if isinstance(o, list):
        return [strip(x) for x in o]
    return o
ok = True
for rel in ["report.json", "seed0/report.json"]:
    a, b = (strip(json.loads((work / s / rel).read_text())) for s in ("old", "new"))
    if a != b:
        ok = False
        sa, sb = (json.dumps(x, indent=1, sort_keys=True).splitlines() for x in (a, b))
        print(f"{rel} differs:\n" + "\n".join(list(difflib.unified_diff(sa, sb, lineterm=""))[:40]))
for marker in sorted((work / "old" / "seed0").glob("*/.stage.json")):
    other = work / "new" / marker.relative_to(work / "old")
    ka = json.loads(marker.read_text()).get("key")
    kb = json.loads(other.read_text()).get("key") if other.exists() else None
    if ka != kb:
        ok = False
        print(f"stage key differs: {marker.parent.name}")
print("same report and stage keys" if ok else "DIFFERENT")
sys.exit(0 if ok else 1)
PY
