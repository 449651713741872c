#!/usr/bin/env bash
# The amodal-mask study: `pvnet --amodal` on duck at the steps that hold the cpu profile's 30 minutes,
# one model per seed, each scored by amodal_probe.py (the search choosing by the visible and by the
# amodal mask, the same network outputs) on the benchmark's `lmo` test set and the lmo-like validation
# set. Resumable: a finished model is skipped, an interrupted one resumed, a finished probe kept.
#
#   bash scripts/experiments/amodal_study.sh                  # seeds 0, 1, 2 (about 40 minutes each here)
#   SEEDS=0,2 STEPS=2700 bash scripts/experiments/amodal_study.sh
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
OBJ=duck
start=$(date +%s)
log() { echo "== $(date -u +%T) ($(( ($(date +%s) - start) / 60 )) min) $*"; }

data="$PVBENCH_WORKSPACE/datasets/$OBJ-train"
log "training set (the benchmark's: 1,600 images, occlusion 0:0.6)"
"$PV" render --objects "$OBJ" --occlusion 0:0.6 --split train --count 1600 --out "$data" --workers 2 --no-check
log "test sets: the benchmark's lmo protocol and the lmo-like validation set"
"$VENV/bin/python" - "$OBJ" "$COUNT" <<'EOF'
import sys
from pvbench.benchmark.protocols import parse_protocols
from pvbench.benchmark.run import _render_protocol_set
from pvbench.objects import LINEMOD_IDS

obj, count = sys.argv[1], int(sys.argv[2])
for p in parse_protocols(["lmo"]):
    _render_protocol_set(p, obj, LINEMOD_IDS[obj], count, None, 1, "auto", False)  # one worker: no process pool for a script read from stdin
EOF
"$PV" render --objects "$OBJ" --occlusion 0.2:0.7 --occluders objects --one-per-image --seed 7009 \
  --split test --count "$COUNT" --out "$OUT/protocols/lmo-val/$OBJ" --workers 2 --no-check
mkdir -p "$OUT/protocols"
ln -sfn "$(realpath "$PVBENCH_WORKSPACE/protocols/lmo")" "$OUT/protocols/lmo"

for seed in ${SEEDS//,/ }; do
  model="$OUT/models/pvnet-amodal-$OBJ-cpu-seed$seed"
  again=(); [ -f "$model/checkpoint.pt" ] && again=(--resume)
  log "seed $seed: pvnet --amodal, $STEPS steps"
  "$PV" train --variant pvnet --objects "$OBJ" --data "$data" --seed "$seed" --profile cpu --amodal \
    --steps "$STEPS" --out "$model" --no-progress "${again[@]}"
  for set in lmo lmo-val; do
    res="$OUT/seed$seed-$set.json"
    [ -f "$res" ] && { log "seed $seed: $set probe kept"; continue; }
    log "seed $seed: probe on $set"
    "$VENV/bin/python" scripts/experiments/amodal_probe.py "$model" "$OUT/protocols" "$OBJ" "$set" "$COUNT" "$res.part" \
      | tee "$OUT/seed$seed-$set.txt"
    mv "$res.part" "$res"
  done
done
log "total"
