#!/usr/bin/env bash
# Grows the 25M matrix from three to five passing seeds a variant, under the protocol of the shipped seeds
# (docs/RESULTS.md, twenty-ninth session, where this plan was fixed before any of its runs started).
# Two lanes, one process each, one thread each; each lane takes its variants in turn, first every variant's
# fourth seed, then every variant's fifth. For one run of variant V and seed S:
#   1. train, resuming whatever is there:  dmps-verify train ... --out $ROOT/V/seedS   (the shipped recipe)
#   2. the failed-run rule on its training log (scripts/failed_runs.py); a failed run is kept and reported,
#      and the variant goes on to its next seed number;
#   3. the choice of the iterate on 80 validation episodes (scripts/select_snapshot.py, seeds 20,000,000 on);
#   4. the chosen iterate copied byte for byte into $STAGE/V/seedS (scripts/take_iterate.py);
#   5. its evaluation, 200 dense episodes from seed 10,000,000, cached beside it (dmps-verify evaluate).
# Every step is skipped when its output is there, so the script can be stopped and started again.
# The runs and their logs go to $ROOT; what a later session needs, on any machine, goes to $STAGE (tracked):
# the staged seeds, and in $STAGE/log the choices of the iterate, the rule's verdicts and each step's
# wall-clock seconds (times.tsv: step, variant, seed, seconds).
#   ROOT (default runs/m25x), STAGE (default docs/results/m25x), TARGET (default 5 passing seeds),
#   LANE1 / LANE2: a lane's variants, each as VARIANT:SEED,SEED,... (the seed numbers to try, in order).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=${ROOT:-runs/m25x}
STAGE=${STAGE:-docs/results/m25x}
TARGET=${TARGET:-5}
SHIPPED=dmps_verify/models
# The shipped seeds count towards TARGET; the next numbers follow the seeds already tried (docs/RESULTS.md):
# DMPS-MAPPO tried 0-5 (1 and 5 failed; 4 passed and was not shipped, its files are not on this machine),
# rs tried 0-3 (1 failed), the others 0-2.
LANE1=${LANE1:-"dmps:4,6,7,8 dmps-no-grad:3,4,5,6 rs:4,5,6,7"}
LANE2=${LANE2:-"am:3,4,5,6 dmps-no-pred:3,4,5,6 vanilla:3,4,5,6"}
mkdir -p "$ROOT" "$STAGE/log"
PY=.venv/bin/python

stamp() { printf '%s\t%s\t%s\t%s\n' "$1" "$2" "$3" "$4" >> "$STAGE/log/times.tsv"; }

passing() {  # the variant's passing seeds: shipped ones plus the staged new ones
  local v=$1
  local n
  n=$(find "$SHIPPED/$v" -maxdepth 2 -name final.json | wc -l)
  n=$((n + $(find "$STAGE/$v" -maxdepth 2 -name final.json 2>/dev/null | wc -l)))
  echo "$n"
}

one_run() {  # trains and processes one seed; returns 1 when the run failed the rule
  local v=$1 s=$2
  local run="$ROOT/$v/seed$s" sel="$STAGE/log/sel_${v}_seed$s.json" dest="$STAGE/$v/seed$s"
  local extra=(--set crossing=true --set curriculum=light:0.24 --set snapshot_every=10 --set snapshot_from=0.6)
  case $v in dmps*) extra+=(--set dmps_horizon=20 --set safety_tolerance=0.05) ;; esac
  local t0
  if [ ! -f "$run/final.json" ]; then
    t0=$(date +%s)
    echo "$(date -u +%H:%M) train $v seed $s"
    OMP_NUM_THREADS=1 .venv/bin/dmps-verify train --variant "$v" --seed "$s" --steps 25000000 --num-envs 64 \
      --out "$run" --compile --resume "${extra[@]}" > "$ROOT/train_${v}_seed$s.log" 2>&1
    stamp train "$v" "$s" $(( $(date +%s) - t0 ))
  fi
  if [ ! -f "$run/final.json" ]; then
    echo "$(date -u +%H:%M) $v seed $s: training stopped before its budget (see $ROOT/train_${v}_seed$s.log)"
    exit 1
  fi
  local rule
  rule=$($PY scripts/failed_runs.py "$run")
  echo "$(date -u +%H:%M) $rule"
  echo "$rule" >> "$STAGE/log/rule.txt"
  case $rule in *FAILED*) return 1 ;; esac
  if [ ! -f "$sel" ]; then
    t0=$(date +%s)
    echo "$(date -u +%H:%M) select $v seed $s"
    (cd scripts && OMP_NUM_THREADS=1 ../$PY select_snapshot.py "../$run" dense 80 --json "../$sel") \
      > "$ROOT/select_${v}_seed$s.log" 2>&1
    stamp select "$v" "$s" $(( $(date +%s) - t0 ))
  fi
  if [ ! -f "$dest/final.json" ]; then
    local best
    best=$($PY -c "import json,sys; print(json.load(open(sys.argv[1]))['best']['name'])" "$sel")
    $PY scripts/take_iterate.py "$run" "$best" "$dest" --selection "$sel"
  fi
  if [ ! -f "$dest/eval_dense_200.json" ]; then
    t0=$(date +%s)
    echo "$(date -u +%H:%M) evaluate $v seed $s"
    OMP_NUM_THREADS=1 .venv/bin/dmps-verify evaluate --scenario dense --episodes 200 --variants "$v" \
      --models "$STAGE" --out "$ROOT/eval_$v" > "$ROOT/eval_${v}_seed$s.log" 2>&1
    stamp evaluate "$v" "$s" $(( $(date +%s) - t0 ))
  fi
  return 0
}

lane() {  # one pass over the lane's variants, each brought to $1 passing seeds
  local want=$1
  shift
  local item v s
  for item in "$@"; do
    v=${item%%:*}
    IFS=, read -r -a seeds <<< "${item#*:}"
    for s in "${seeds[@]}"; do
      if [ "$(passing "$v")" -ge "$want" ]; then break; fi
      if [ -f "$STAGE/$v/seed$s/final.json" ]; then continue; fi
      one_run "$v" "$s" || echo "$(date -u +%H:%M) $v seed $s failed the rule; next seed"
    done
  done
}

run_lane() {
  local want
  for ((want = 4; want <= TARGET; want++)); do
    # shellcheck disable=SC2086
    lane "$want" $1
  done
}

run_lane "$LANE1" > "$ROOT/lane1.log" 2>&1 &
run_lane "$LANE2" > "$ROOT/lane2.log" 2>&1 &
wait
echo "extend_seeds: done; passing seeds per variant:"
for v in dmps vanilla rs am dmps-no-pred dmps-no-grad; do echo "  $v $(passing "$v")"; done
