#!/usr/bin/env bash
# Trains every variant x seed into dmps_verify/models/<variant>/seed<k>/, one run at a time,
# resuming whatever is already there (a run whose final checkpoint exists is skipped). Safe to
# stop and start again. Each run's wall-clock time is appended to runs/train_times.tsv.
#   STEPS (default 5e7 agent-steps), SEEDS (default "0 1 2"), VARIANTS (default all six).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-50000000}
SEEDS=${SEEDS:-"0 1 2"}
VARIANTS=${VARIANTS:-"dmps vanilla rs am dmps-no-pred dmps-no-grad"}
mkdir -p runs
for seed in $SEEDS; do
  for variant in $VARIANTS; do
    out="dmps_verify/models/$variant/seed$seed"
    if [ -f "$out/final.json" ] && .venv/bin/python - "$out" "$STEPS" <<'PY'
import json, sys
info = json.load(open(f"{sys.argv[1]}/final.json"))["info"]
sys.exit(0 if info["agent_steps"] >= int(float(sys.argv[2])) else 1)
PY
    then
      echo "skip $variant seed $seed (done)"
      continue
    fi
    start=$(date +%s)
    .venv/bin/dmps-verify train --variant "$variant" --seed "$seed" --steps "$STEPS" --out "$out" --compile --resume
    printf '%s\t%s\t%s\t%s\n' "$variant" "$seed" "$STEPS" "$(( $(date +%s) - start ))" >> runs/train_times.tsv
    rm -f "$out/latest.safetensors" "$out/latest.json"  # ship the weights only; resume state is not needed
    rm -rf "$out/tb"
  done
done
