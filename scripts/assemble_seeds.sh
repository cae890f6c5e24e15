#!/usr/bin/env bash
# Puts the five-seed matrix of the twenty-ninth session's plan (docs/RESULTS.md) together in one folder, for
# scripts/ship_models.sh: every variant's shipped seeds (dmps_verify/models/V/seedK) and its staged new seeds
# (docs/results/m25x/V/seedK), each seed's files as scripts/ship_models.sh copies them.
# Refuses unless every variant has exactly TARGET seeds (default 5): the plan adds no sixth and drops none.
#   OUT (default runs/five), STAGE (default docs/results/m25x), TARGET (default 5).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/five}
STAGE=${STAGE:-docs/results/m25x}
TARGET=${TARGET:-5}
SHIPPED=dmps_verify/models
VARIANTS=$(.venv/bin/python -c "from controllers.variants import VARIANTS; print(' '.join(VARIANTS))")

seeds_of() {  # the seed folders holding a final.json under $1/$2
  find "$1/$2" -mindepth 1 -maxdepth 1 -type d -name 'seed*' -exec test -f '{}/final.json' ';' -print 2>/dev/null \
    | sort
}

for v in $VARIANTS; do
  n=$(( $(seeds_of "$SHIPPED" "$v" | wc -l) + $(seeds_of "$STAGE" "$v" | wc -l) ))
  if [ "$n" -ne "$TARGET" ]; then
    echo "assemble_seeds: $v has $n seeds (shipped plus staged), the plan needs exactly $TARGET" >&2
    exit 1
  fi
  dup=$( { seeds_of "$SHIPPED" "$v"; seeds_of "$STAGE" "$v"; } | xargs -r -n1 basename | sort | uniq -d)
  if [ -n "$dup" ]; then
    echo "assemble_seeds: $v has $dup both shipped and staged" >&2
    exit 1
  fi
done
rm -rf "${OUT:?}"
for v in $VARIANTS; do
  for run in $(seeds_of "$SHIPPED" "$v") $(seeds_of "$STAGE" "$v"); do
    k=$(basename "$run")
    mkdir -p "$OUT/$v/$k"
    cp "$run"/final.safetensors "$run"/final.json "$OUT/$v/$k"/
    for f in "$run"/config.json "$run"/eval_*.json; do
      if [ -f "$f" ]; then cp "$f" "$OUT/$v/$k"/; fi
    done
    echo "assembled $OUT/$v/$k from $run"
  done
done
