#!/bin/bash
# Isolated pickup from replayed VLA@10 handovers (issue 18 items 5 and 7; BENCHMARKS.md "Isolated pickup from
# replayed handovers"), on the specialist design table's stack: ROOT/base is the shipped seed-0 stack (vla,
# encoder) and ROOT/design/D-s<seed>/specialist-pickup the default learner's pickup specialists, as
# scripts/specialist-design-table.sh leaves them.
#
#   scripts/specialist-design-table.sh runs && scripts/isolated-replay.sh runs      # ≈ 3 min on one core
#
# It records the 60 entries with their reset seeds and entry steps (entry seeds 6·10¹¹ + i, never held-out or
# validation seeds), evaluates VLA@10 and oracle-routed RLT under each specialist from the same replayed entries
# (ROOT/replay/<cell>/report.json), then, as the reference the replay must reproduce, the same methods' full
# episodes on the same 60 entry-seed scenes (ROOT/replay/<cell>/entry-seeds/report.json).
set -euo pipefail
ROOT=${1:-runs}
B=${ROUTERLT:-target/release/routerlt}
SEEDS=${SEEDS:-101 102 103}
VARIANTS=${VARIANTS:-D}   # which design-table variants' specialists (e.g. VARIANTS="W P")
base=$ROOT/base
E=$base/entries-pickup-replay.json
[ -e "$E" ] || $B collect entries --run "$base" --phase pickup --episodes 60 --out "$E"
link() { # DIR NAME TARGET
  mkdir -p "$1"
  ln -sfn "$(realpath "$3")" "$1/$2"
}
cells=(base)
for s in $SEEDS; do for v in $VARIANTS; do cells+=("$v-s$s"); done; done
for c in "${cells[@]}"; do
  d=$ROOT/replay/$c
  m=oracle-rlt
  [ "$c" = base ] && m=vla@10
  for sub in "$d" "$d/entry-seeds"; do
    link "$sub" vla "$base/vla"
    link "$sub" encoder "$base/encoder"
    [ "$c" = base ] || link "$sub" specialist-pickup "$ROOT/design/$c/specialist-pickup"
  done
  $B eval --run "$d" --method $m --entry-state pickup --entry-offsets "$E" --entry-mode replay --workers 1 \
    > "$d/iso-replay.log"
  head -1 "$d/iso-replay.log"
  $B eval --run "$d/entry-seeds" --method $m --episode-seed 600000000000 --episodes 60 --workers 1 \
    > "$d/entry-seeds/full.log"
  head -1 "$d/entry-seeds/full.log"
done
if [ "$VARIANTS" = D ]; then python3 scripts/isolated-failures.py "$ROOT" $SEEDS; fi
