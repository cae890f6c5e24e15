#!/usr/bin/env bash
# Grows the 25M matrix from three to five passing seeds a variant, under the protocol of the shipped seeds
# (docs/RESULTS.md, twenty-ninth session, where this plan was fixed before any of its runs started).
# Two lanes, one process each, one thread each; each lane takes its variants in turn, first every variant's
# fourth seed, then every variant's fifth. Each run goes through the shipped pipeline (scripts/pipeline_lib.sh:
# train, the failed-run rule, the choice of the iterate, its copy, its evaluation); a run that fails the rule is
# kept and reported, and the variant goes on to its next seed number. Every step is skipped when its output is
# there, so the script can be stopped and started again.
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

THREADS=1
# shellcheck source=scripts/pipeline_lib.sh
source scripts/pipeline_lib.sh

passing() {  # the variant's passing seeds: shipped ones plus the staged new ones
  local v=$1
  local n
  n=$(find "$SHIPPED/$v" -maxdepth 2 -name final.json | wc -l)
  n=$((n + $(find "$STAGE/$v" -maxdepth 2 -name final.json 2>/dev/null | wc -l)))
  echo "$n"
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
