#!/usr/bin/env bash
# The whole paper table as one measurement (issue 24, item 4): `routerlt reproduce` for both tasks × 3 training
# seeds, the six seeds as parallel processes, each under /usr/bin/time -v; then the two three-seed reports from the
# cached stages, and a summary of the wall and CPU per process and per stage (from each stage's .stage.json).
#
#   scripts/paper-table.sh BIN ROOT [SEEDS]
#
# BIN is the routerlt binary (say target/release/routerlt, or a `--features fast-kernels` build), ROOT a folder
# this script creates (it refuses one that exists, so that no earlier stage is silently reused and the times are
# of a run from scratch). Run it on otherwise idle cores: the measurement is the wall time. EXTRA holds more
# arguments for every `reproduce` (say EXTRA="--profile tiny" for a quick check of the script itself).
set -euo pipefail
BIN=${1:?usage: scripts/paper-table.sh BIN ROOT [SEEDS]}
ROOT=${2:?usage: scripts/paper-table.sh BIN ROOT [SEEDS]}
SEEDS=${3:-3}
TASKS="pick-place cable-insertion"
read -ra extra <<< "${EXTRA:-}"
[[ "$SEEDS" =~ ^[1-9][0-9]*$ ]] || { echo "error: SEEDS must be a positive integer, not '$SEEDS'" >&2; exit 2; }
[ -x "$BIN" ] || { echo "error: $BIN is not an executable" >&2; exit 2; }
[ -x /usr/bin/time ] || { echo "error: /usr/bin/time is missing (apt-get install time)" >&2; exit 2; }
if [ -e "$ROOT" ]; then echo "error: $ROOT exists; the table is measured from scratch into a new folder" >&2; exit 2; fi
mkdir -p "$ROOT/logs"
nproc > "$ROOT/logs/nproc"
date -u +%FT%TZ > "$ROOT/logs/start"
start=$(date +%s)
pids=()
# Background jobs of a script ignore SIGINT, so an interrupted table would leave its seeds running: stop them.
trap 'kill "${pids[@]}" 2> /dev/null' INT TERM
for task in $TASKS; do
  for ((s = 0; s < SEEDS; s++)); do
    /usr/bin/time -v -o "$ROOT/logs/$task-seed$s.time" \
      "$BIN" reproduce --task "$task" --seeds "$SEEDS" --only-seed "$s" --run "$ROOT/$task" ${extra[@]+"${extra[@]}"} \
      > "$ROOT/logs/$task-seed$s.log" 2>&1 &
    pids+=($!)
  done
done
failed=0
for p in "${pids[@]}"; do wait "$p" || failed=1; done
trap - INT TERM
end=$(date +%s)
echo "$((end - start))" > "$ROOT/logs/wall_s"
if [ "$failed" = 0 ]; then
  # Every stage is cached now: these only assemble the three-seed reports (seconds).
  for task in $TASKS; do
    "$BIN" reproduce --task "$task" --seeds "$SEEDS" --run "$ROOT/$task" ${extra[@]+"${extra[@]}"} \
      > "$ROOT/logs/$task-report.log" 2>&1 ||
      { echo "error: assembling the $task report failed; see $ROOT/logs/$task-report.log" >&2; failed=1; }
  done
fi
python3 "$(dirname "$0")/paper-table-summary.py" "$ROOT" | tee "$ROOT/summary.md"
if [ "$failed" != 0 ]; then echo "error: a seed's process failed (its exit status is in the table); see $ROOT/logs/*.log" >&2; exit 1; fi
