#!/usr/bin/env bash
# The amodal-mask study: `pvnet --amodal` at the steps that hold the cpu profile's 30 minutes, one model
# per seed, each scored by amodal_probe.py (the search choosing by the visible and by the amodal mask, the
# same network outputs) on the benchmark's `lmo` test set and the lmo-like validation set. Resumable: a
# finished model is skipped, an interrupted one resumed, a finished probe kept.
#
#   bash scripts/experiments/amodal_study.sh                  # duck seeds 0, 1, 2 (10-40 minutes each)
#   SEEDS=0,2 STEPS=2700 OBJ=cat bash scripts/experiments/amodal_study.sh
#   MODE=head OBJ=cat SEEDS=0 bash scripts/experiments/amodal_study.sh
#       # the amodal rows learnt as a last-layer fine-tuning of the benchmark's finished pvnet (the
#       # strategy pvnet-vc is trained with, HEAD_STEPS steps), and that pvnet probed on the same sets
#   MODE=branch SEEDS=0,1,2 bash scripts/experiments/amodal_study.sh
#       # an amodal branch (--amodal-branch) trained alone on the benchmark's finished pvnet (strategy
#       # amodal-branch, BRANCH_STEPS steps): every other weight is that pvnet's, so its visible choice is
#       # the plain recipe's poses and the amodal choice is the only change
#
# The plain models it is compared with are the benchmark's (scripts/benchmark_cpu.sh, the same training
# set and protocols under the same workspace).
set -euo pipefail
cd "$(dirname "$0")/../.."
VENV=${VENV:-.venv}
PV="$VENV/bin/pvbench"
export PVBENCH_WORKSPACE=${PVBENCH_WORKSPACE:-workspace/cpu-benchmark}
OUT=${OUT:-workspace/exp-amodal}
SEEDS=${SEEDS:-0,1,2}
STEPS=${STEPS:-2700}
COUNT=${COUNT:-60}
OBJ=${OBJ:-duck}
MODE=${MODE:-full}
HEAD_STEPS=${HEAD_STEPS:-1500}
BRANCH_STEPS=${BRANCH_STEPS:-1500}
case "$MODE" in full|head|branch) ;; *) echo "MODE: '$MODE'; expected full, head or branch" >&2; exit 2;; esac
start=$(date +%s)
log() { echo "== $(date -u +%T) ($(( ($(date +%s) - start) / 60 )) min) $*"; }

data="$PVBENCH_WORKSPACE/datasets/$OBJ-train"
log "training set (the benchmark's: 1,600 images, occlusion 0:0.6)"
"$PV" render --objects "$OBJ" --occlusion 0:0.6 --split train --count 1600 --out "$data" --workers 2 --no-check
log "test sets: the benchmark's lmo protocol and the lmo-like validation set"
"$PV" render --protocol lmo --objects "$OBJ" --count "$COUNT" --workers 2 --no-check
"$PV" render --objects "$OBJ" --occlusion 0.2:0.7 --occluders objects --one-per-image --seed 7009 \
  --split test --count "$COUNT" --out "$OUT/protocols/lmo-val/$OBJ" --workers 2 --no-check
mkdir -p "$OUT/protocols"
ln -sfn "$(realpath "$PVBENCH_WORKSPACE/protocols/lmo")" "$OUT/protocols/lmo"

# probe MODEL NAME SET MASKS: amodal_probe.py's verdicts in $OUT/NAME-SET.json (kept when there)
probe() {
  local res="$OUT/$2-$3.json"
  [ -f "$res" ] && { log "$2: $3 probe kept"; return; }
  log "$2: probe on $3 ($4)"
  "$VENV/bin/python" scripts/experiments/amodal_probe.py "$1" "$OUT/protocols" "$OBJ" "$3" "$COUNT" "$res.part" "$4" \
    | tee "$OUT/$2-$3.txt"
  mv "$res.part" "$res"
}

for seed in ${SEEDS//,/ }; do
  sfx=""; [ "$seed" != 0 ] && sfx="-seed$seed"
  again=()
  if [ "$MODE" = full ]; then
    name="seed$seed"; [ "$OBJ" != duck ] && name="$OBJ-seed$seed"
    model="$OUT/models/pvnet-amodal-$OBJ-cpu-seed$seed"
    [ -f "$model/checkpoint.pt" ] && again=(--resume)
    log "seed $seed: pvnet --amodal, $STEPS steps"
    "$PV" train --variant pvnet --objects "$OBJ" --data "$data" --seed "$seed" --profile cpu --amodal \
      --steps "$STEPS" --out "$model" --no-progress "${again[@]}"
  else  # head or branch: a fine-tuning of the benchmark's finished pvnet
    plain="$PVBENCH_WORKSPACE/models/pvnet-$OBJ-cpu$sfx"
    [ -f "$plain/checkpoint.pt" ] || { echo "$plain: no trained pvnet (run scripts/benchmark_cpu.sh first)" >&2; exit 2; }
    name="$MODE-$OBJ-seed$seed"
    model="$OUT/models/pvnet-amodal-$MODE-$OBJ-cpu-seed$seed"
    [ -f "$model/checkpoint.pt" ] && again=(--resume)
    if [ "$MODE" = branch ]; then
      what="an amodal branch trained alone on $plain"; tune=(--amodal-branch --strategy amodal-branch --steps "$BRANCH_STEPS")
    else
      what="the amodal rows as a last-layer fine-tuning of $plain"; tune=(--amodal --strategy vc-head --steps "$HEAD_STEPS")
    fi
    log "seed $seed: $what, ${tune[-1]} steps"
    "$PV" train --variant pvnet --objects "$OBJ" --data "$data" --seed "$seed" --profile cpu "${tune[@]}" \
      --init-from "$plain" --out "$model" --no-progress "${again[@]}"
    if [ "$MODE" = head ]; then
      for set in lmo lmo-val; do probe "$plain" "plain-$OBJ-seed$seed" "$set" visible; done
    fi
  fi
  for set in lmo lmo-val; do probe "$model" "$name" "$set" visible,amodal; done
done
log "total"
