#!/usr/bin/env bash
# Trains every variant x seed into $OUT_ROOT/<variant>/seed<k>/ (default OUT_ROOT: dmps_verify/models,
# the shipped models), PARALLEL runs at a time
# (default 2, one thread each: on this 2-core machine two single-thread runs give about twice the
# agent-steps/s of one two-thread run), resuming whatever is already there (a run whose final
# checkpoint has the budget is skipped). Safe to stop and start again. Each run's wall-clock time
# is appended to runs/train_times.tsv and its log goes to runs/train_logs/<OUT_ROOT>_<variant>_seed<k>.log
# (OUT_ROOT with / as _, so two matrices trained side by side keep their logs apart).
# The defaults are the settings of the shipped models (docs/RESULTS.md).
#   STEPS (default 1.5e7 agent-steps), SEEDS (default "0 1 2"), VARIANTS (default all six),
#   PARALLEL (default 2), NUM_ENVS (default 32), OUT_ROOT (default dmps_verify/models),
#   SET (default "crossing=true", the shipped models' observation: space-separated NAME=VALUE training settings,
#   each passed as --set NAME=VALUE; SET= trains without them),
#   DMPS_SET (default "dmps_horizon=20 safety_tolerance=0.05": added to SET for the three DMPS variants).
set -euo pipefail
cd "$(dirname "$0")/.."
export STEPS=${STEPS:-15000000}
SEEDS=${SEEDS:-"0 1 2"}
VARIANTS=${VARIANTS:-"dmps vanilla rs am dmps-no-pred dmps-no-grad"}
PARALLEL=${PARALLEL:-2}
export NUM_ENVS=${NUM_ENVS:-32}
export OUT_ROOT=${OUT_ROOT:-dmps_verify/models}
export SET=${SET-"crossing=true"}
export DMPS_SET=${DMPS_SET-"dmps_horizon=20 safety_tolerance=0.05"}
mkdir -p runs/train_logs

run_one() {
  local variant=$1 seed=$2
  local out="$OUT_ROOT/$variant/seed$seed"
  if [ -f "$out/final.json" ] && .venv/bin/python - "$out" "$STEPS" <<'PY'
import json, sys
info = json.load(open(f"{sys.argv[1]}/final.json"))["info"]
sys.exit(0 if info["agent_steps"] >= int(float(sys.argv[2])) else 1)
PY
  then
    echo "skip $variant seed $seed (done)"
    return 0
  fi
  local start item
  local extra=()
  local settings=$SET
  case $variant in dmps*) settings="$SET $DMPS_SET" ;; esac
  for item in $settings; do extra+=(--set "$item"); done
  local log="runs/train_logs/${OUT_ROOT//\//_}_${variant}_seed${seed}.log"
  start=$(date +%s)
  OMP_NUM_THREADS=1 .venv/bin/dmps-verify train --variant "$variant" --seed "$seed" --steps "$STEPS" \
    --num-envs "$NUM_ENVS" --out "$out" --compile --resume "${extra[@]}" > "$log" 2>&1
  printf '%s\t%s\t%s\t%s\n' "$variant" "$seed" "$STEPS" "$(( $(date +%s) - start ))" >> runs/train_times.tsv
  rm -f "$out/latest.safetensors" "$out/latest.json"  # ship the weights only; resume state is not needed
  rm -rf "$out/tb"
  echo "done $variant seed $seed"
}
export -f run_one

for seed in $SEEDS; do
  for variant in $VARIANTS; do
    echo "$variant $seed"
  done
done | xargs -P "$PARALLEL" -L 1 bash -c 'run_one "$0" "$1"'
