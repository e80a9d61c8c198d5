#!/bin/bash
# The relabelled router with a strict (k = 0) grid on the specialist design table's D cells (BENCHMARKS.md
# "Router labels from the deployed policy"). Usage: scripts/relabel-k0.sh ROUTERLT_BINARY CELL_DIR...
# Each CELL_DIR holds vla, encoder, demos, specialist-pickup, routing and router (a D cell of
# scripts/specialist-design-table.sh); router-relabel/, traces/ and report.json are (re)written there.
set -euo pipefail
B=$1; shift
ITEMS="tomato sauce,butter,chocolate pudding"
for d in "$@"; do
  "$B" train router --run "$d" --window 2 --stride-seconds 0.5 --delta-r 1 --epochs 100 --batch-size 256 --lr 1e-3 \
    --patience 15 --seed 87109 --recall-floor 1 --false-entry-ceiling 0.1 --tolerance 0 --force \
    --relabel-rounds 1 --task "$ITEMS" --image-size 64 > "$d/router-relabel.log" 2>&1
  "$B" eval --run "$d" --method routerlt-relabel --workers 1 > "$d/routerlt-relabel.log" 2>&1
  "$B" analyze --traces "$d/traces/routerlt-relabel-seed0.jsonl" --out "$d/analysis-routerlt-relabel.json" \
    > "$d/analyze-routerlt-relabel.txt" 2>&1
  echo "$d: $(tail -2 "$d/routerlt-relabel.log" | head -1)"
done
