#!/bin/bash
# The specialist design table of BENCHMARKS.md (issue 18 item 6): one pickup specialist per (variant, RL seed) on
# the same generalist, encoder, demonstrations and entry states — the shipped seed-0 stack — then oracle-routed
# RLT on the 60 held-out episodes and the isolated pickup from VLA@10's recorded entry offsets (--entry-mode offset;
# scripts/isolated-replay.sh gives the replayed-handover numbers). Deciding uses the
# validation column (training-validation seeds); the held-out columns are reported, not tuned on.
#
#   scripts/specialist-design-table.sh [ROOT]          # all cells (≈ 15 min each on one core; run two at once:
#   JOBS=2 scripts/specialist-design-table.sh runs     #   JOBS cells in parallel)
#   python3 scripts/specialist-design-table.py ROOT/design
#   VARIANTS="W P" JOBS=2 scripts/specialist-design-table.sh runs   # only these variants
#
# Variants: D (default), R (residual), S05 (σ 0.05), Q (Q-scale normalization), and the upper-bound pair, both
# trained from the warm-up rollouts only because recorded demonstrations hold no target pose: W (the default
# learner without demonstrations, the control) and P (the same with the privileged target pose in q_t). The budget
# pair: B (the default learner, without D's stage-4 rows) and E400 (the same with 400 online episodes, not 200).
set -euo pipefail
ROOT=${1:-runs}
JOBS=${JOBS:-1}
VARIANTS=${VARIANTS:-D R S05 Q W P}
B=${ROUTERLT:-target/release/routerlt}
ITEMS="tomato sauce,butter,chocolate pudding"
base=$ROOT/base
if [ ! -e "$base/entries-pickup.json" ]; then
  mkdir -p "$base"
  cp -r crates/routerlt/assets/demo-stack/vla crates/routerlt/assets/demo-stack/encoder "$base/"
  # Stage 0 of `reproduce --profile default --only-seed 0` (seed = stage_seed(0, 1) = 7919).
  $B demos --task pick-place --episodes 300 --noise 0.15 --dart --seed 7919 --successes-only --out "$base/demos" \
    --item "$ITEMS" --image-size 64 --quiet
  $B collect entries --run "$base" --phase pickup --episodes 60
  $B eval --run "$base" --method vla@10 --entry-state pickup --entry-offsets "$base/entries-pickup.json" --entry-mode offset
  $B eval --run "$base" --method vla@10
fi

cell() { # NAME SEED FLAGS...
  set -euo pipefail  # xargs' `bash -c` does not inherit the script's options
  local name=$1 seed=$2; shift 2
  local d=$ROOT/design/$name-s$seed
  mkdir -p "$d"
  for p in vla encoder demos entries-pickup.json; do [ -e "$d/$p" ] || ln -s "../../base/$p" "$d/$p"; done
  local demos=(--offline-demos "$d/demos")
  case $name in W | P) demos=() ;; esac
  if [ ! -e "$d/specialist-pickup/.done" ]; then
    /usr/bin/time -f "%e s wall" -o "$d/train.time" $B train specialist --task pick-place --phase pickup --run "$d" \
      --item "$ITEMS" "${demos[@]}" --seed "$seed" --force "$@" > "$d/train.log" 2>&1
    touch "$d/specialist-pickup/.done"
  fi
  $B eval --run "$d" --method oracle-rlt --entry-state pickup --entry-offsets "$d/entries-pickup.json" --entry-mode offset \
    --workers 1 > "$d/iso.log" 2>&1
  $B eval --run "$d" --method oracle-rlt --workers 1 > "$d/full.log" 2>&1
  if [ "$name" = D ]; then
    # Stage 4 as `reproduce` runs it for training seed 0 (seeds stage_seed(0, 10) and stage_seed(0, 11)), under
    # this cell's specialist, then RouteRLT on the same held-out episodes.
    $B collect routing --run "$d" --episodes 60 --env pick-place --task "$ITEMS" --seed 79190 --val-fraction 0.25 \
      --delta-r 1 --c-vla 10 --c-spec 5 --image-size 64 > "$d/routing.log" 2>&1
    $B train router --run "$d" --window 2 --stride-seconds 0.5 --delta-r 1 --epochs 100 --batch-size 256 --lr 1e-3 \
      --patience 15 --seed 87109 --recall-floor 1 --false-entry-ceiling 0.1 --tolerance 2 --force > "$d/router.log" 2>&1
    $B eval --run "$d" --method routerlt --workers 1 > "$d/routerlt.log" 2>&1
    # One relabel round (routerlt-relabel, BENCHMARKS.md "Router labels from the deployed policy").
    $B train router --run "$d" --window 2 --stride-seconds 0.5 --delta-r 1 --epochs 100 --batch-size 256 --lr 1e-3 \
      --patience 15 --seed 87109 --recall-floor 1 --false-entry-ceiling 0.1 --tolerance 2 --force \
      --relabel-rounds 1 --task "$ITEMS" --image-size 64 > "$d/router-relabel.log" 2>&1
    $B eval --run "$d" --method routerlt-relabel --workers 1 > "$d/routerlt-relabel.log" 2>&1
    for m in routerlt routerlt-relabel; do
      $B analyze --traces "$d/traces/$m-seed0.jsonl" --out "$d/analysis-$m.json" > "$d/analyze-$m.txt" 2>&1
    done
  fi
  echo "$name s$seed done"
}

flags() { # VARIANT → its flags
  case $1 in
    D | W | B) ;;
    E400) echo --episodes 400 ;;
    R) echo --residual-bound 0.25 ;;
    S05) echo --action-std 0.05 ;;
    Q) echo --q-normalize ;;
    P) echo --privileged-pose ;;
    *) echo "unknown variant $1" >&2; exit 2 ;;
  esac
}
CELLS=()
for s in 101 102 103; do
  for v in $VARIANTS; do CELLS+=("$v $s $(flags "$v")"); done
done
export -f cell; export ROOT B ITEMS
printf '%s\n' "${CELLS[@]}" | xargs -P "$JOBS" -I{} bash -c 'cell {}'
