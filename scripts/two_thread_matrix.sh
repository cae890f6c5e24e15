#!/usr/bin/env bash
# The two-thread matrix (docs/RESULTS.md, thirty-fifth session, where this plan was fixed before any of its new
# runs started): five passing seeds a variant, every run trained alone on the machine with OMP_NUM_THREADS=2 and
# put through the shipped pipeline (scripts/pipeline_lib.sh) on two threads before the next run starts, so that
# nothing else shares the cores while a run trains. One lane, in rounds: round r brings each variant, in the
# order of ORDER, to r passing seeds, trying its seed numbers (SEEDS_<variant>) in turn. A run that fails the
# rule is kept, listed in $STAGE/log/failed.txt and never trained again, and its variant takes its next number.
# Every step is skipped when its output is there, so the script can be stopped and started again; a run cut off
# mid-training resumes from its last checkpoint (runs/ is not tracked, so on a new machine it starts again).
# No training starts at or after STOP_TRAIN (UTC, HH:MM; default: none), so that a session keeps time for its
# own checks; a run already trained is still processed.
#   ROOT (default runs/m2t), STAGE (default docs/results/m2t, tracked), TARGET (default 5), STOP_TRAIN.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=${ROOT:-runs/m2t}
STAGE=${STAGE:-docs/results/m2t}
TARGET=${TARGET:-5}
STOP_TRAIN=${STOP_TRAIN:-}
THREADS=2
PY=.venv/bin/python
ORDER="dmps am dmps-no-grad dmps-no-pred vanilla rs"
# The six runs trained this way in the thirty-third and thirty-fourth sessions come first (they are imported,
# below); then each variant's numbers from 0 up.
declare -A SEEDS=(
  [dmps]="6 0 1 2 3 4 5 7 8 9"
  [am]="1 0 2 3 4 5 6 7 8"
  [dmps-no-grad]="0 1 2 3 4 5 6 7 8"
  [dmps-no-pred]="0 1 2 3 4 5 6 7 8"
  [vanilla]="1 0 2 3 4 5 6 7 8"
  [rs]="2 0 1 3 4 5 6 7 8"
)
mkdir -p "$ROOT" "$STAGE/log"
touch "$STAGE/log/failed.txt"
# shellcheck source=scripts/pipeline_lib.sh
source scripts/pipeline_lib.sh

passing() { find "$STAGE/$1" -maxdepth 2 -name eval_dense_200.json 2>/dev/null | wc -l; }

# STOP_TRAIN names the HH:MM (UTC) within 12 hours either side of the script's start, so that a stop past
# midnight (started 23:00, STOP_TRAIN=00:30) is tomorrow's and one that has just gone by (started 22:44,
# STOP_TRAIN=22:15) is today's.
STOP_EPOCH=
if [ -n "$STOP_TRAIN" ]; then
  if ! [[ "$STOP_TRAIN" =~ ^([01][0-9]|2[0-3]):[0-5][0-9]$ ]]; then
    echo "two_thread_matrix: STOP_TRAIN must be HH:MM (UTC), got '$STOP_TRAIN'" >&2
    exit 2
  fi
  now=$(date -u +%s)
  STOP_EPOCH=$(date -u -d "$(date -u +%F) $STOP_TRAIN" +%s)
  if ((STOP_EPOCH - now < -43200)); then STOP_EPOCH=$((STOP_EPOCH + 86400)); fi
  if ((STOP_EPOCH - now > 43200)); then STOP_EPOCH=$((STOP_EPOCH - 86400)); fi
fi

too_late() {  # true when STOP_TRAIN is set and has passed (a run that still has to train is not started)
  [ -n "$STOP_EPOCH" ] && [ "$(date -u +%s)" -ge "$STOP_EPOCH" ]
}

for ((round = 1; round <= TARGET; round++)); do
  for v in $ORDER; do
    for s in ${SEEDS[$v]}; do
      if [ "$(passing "$v")" -ge "$round" ]; then break; fi
      if [ -f "$STAGE/$v/seed$s/eval_dense_200.json" ]; then continue; fi
      if grep -qx "$v $s" "$STAGE/log/failed.txt"; then continue; fi
      if [ ! -f "$ROOT/$v/seed$s/final.json" ] && too_late; then
        echo "$(date -u +%H:%M) past STOP_TRAIN ($STOP_TRAIN): $v seed $s not started"
        exit 0
      fi
      if ! one_run "$v" "$s"; then
        echo "$v $s" >> "$STAGE/log/failed.txt"
        echo "$(date -u +%H:%M) $v seed $s failed the rule; next seed"
      fi
    done
  done
done
echo "two_thread_matrix: done; passing seeds per variant:"
for v in $ORDER; do echo "  $v $(passing "$v")"; done
