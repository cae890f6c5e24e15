#!/usr/bin/env bash
# Replaces the shipped checkpoints (dmps_verify/models/) with the finished runs under FROM (default
# runs/matrix2): for each <variant>/seed<k>/ its final.safetensors, final.json, config.json and
# cached evaluations (eval_*.json). Resume state (latest.*) and TensorBoard logs stay behind.
# Refuses unless every variant has at least MIN_SEEDS (default 3) finished seeds.
set -euo pipefail
cd "$(dirname "$0")/.."
FROM=${FROM:-runs/matrix2}
MIN_SEEDS=${MIN_SEEDS:-3}
DEST=dmps_verify/models
VARIANTS=$(.venv/bin/python -c "from controllers.variants import VARIANTS; print(' '.join(VARIANTS))")
for v in $VARIANTS; do
  n=0
  for f in "$FROM/$v"/seed*/final.json; do
    if [ -f "$f" ]; then n=$((n + 1)); fi
  done
  if [ "$n" -lt "$MIN_SEEDS" ]; then
    echo "ship_models: $FROM/$v has $n finished seeds, need $MIN_SEEDS" >&2
    exit 1
  fi
done
rm -rf "${DEST:?}"/*/
for v in $VARIANTS; do
  for run in "$FROM/$v"/seed*/; do
    if [ ! -f "$run/final.json" ]; then continue; fi
    target="$DEST/$v/$(basename "$run")"
    mkdir -p "$target"
    cp "$run"/final.safetensors "$run"/final.json "$target"/
    for f in "$run"/config.json "$run"/eval_*.json; do
      if [ -f "$f" ]; then cp "$f" "$target"/; fi
    done
    echo "shipped $target"
  done
done
