# Sourced by scripts/extend_seeds.sh and scripts/two_thread_matrix.sh: the shipped pipeline for one training run
# (the 25M protocol of the shipped seeds, docs/RESULTS.md). For variant V and seed S, one_run V S
#   1. trains, resuming whatever is there:  dmps-verify train ... --out $ROOT/V/seedS   (the shipped recipe)
#   2. applies the failed-run rule to its training log (scripts/failed_runs.py); returns 1 when the run fails it;
#   3. chooses the iterate on 80 validation episodes (scripts/select_snapshot.py, seeds 20,000,000 on);
#   4. copies the chosen iterate byte for byte into $STAGE/V/seedS (scripts/take_iterate.py);
#   5. evaluates it on 200 dense episodes from seed 10,000,000, cached beside it (dmps-verify evaluate).
# Every step is skipped when its output is there, so a caller can be stopped and started again. The caller sets
# ROOT (the runs and their logs), STAGE (the staged seeds; $STAGE/log gets the choices of the iterate, the rule's
# verdicts in rule.txt and each step's wall-clock seconds in times.tsv: step, variant, seed, seconds), PY, and
# THREADS (OMP_NUM_THREADS of every step; 1 when two runs share the cores).

stamp() { printf '%s\t%s\t%s\t%s\n' "$1" "$2" "$3" "$4" >> "$STAGE/log/times.tsv"; }

one_run() {
  local v=$1 s=$2
  local run="$ROOT/$v/seed$s" sel="$STAGE/log/sel_${v}_seed$s.json" dest="$STAGE/$v/seed$s"
  local extra=(--set crossing=true --set curriculum=light:0.24 --set snapshot_every=10 --set snapshot_from=0.6)
  case $v in dmps*) extra+=(--set dmps_horizon=20 --set safety_tolerance=0.05) ;; esac
  local t0
  if [ ! -f "$run/final.json" ]; then
    t0=$(date +%s)
    echo "$(date -u +%H:%M) train $v seed $s"
    OMP_NUM_THREADS=$THREADS .venv/bin/dmps-verify train --variant "$v" --seed "$s" --steps 25000000 \
      --num-envs 64 --out "$run" --compile --resume "${extra[@]}" > "$ROOT/train_${v}_seed$s.log" 2>&1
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
    (cd scripts && OMP_NUM_THREADS=$THREADS ../$PY select_snapshot.py "../$run" dense 80 --json "../$sel") \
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
    OMP_NUM_THREADS=$THREADS .venv/bin/dmps-verify evaluate --scenario dense --episodes 200 --variants "$v" \
      --models "$STAGE" --out "$ROOT/eval_$v" > "$ROOT/eval_${v}_seed$s.log" 2>&1
    stamp evaluate "$v" "$s" $(( $(date +%s) - t0 ))
  fi
  return 0
}
