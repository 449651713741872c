#!/usr/bin/env bash
# Transfer pilot: `pvnet` on duck trained on (a) the plain object scene and (b) the same scene with every
# randomisation of `pvbench render --randomise` (floating layout), the same image count and steps, each scored on
# every protocol (the robot protocols are MuJoCo renders of other scenes: the stand-in for the real-world gap).
#
#   bash scripts/experiments/transfer_pilot.sh                 # STEPS=2000 COUNT=1600 TEST_COUNT=60
#   DATA_PLAIN=workspace/cpu-benchmark/datasets/duck-train bash scripts/experiments/transfer_pilot.sh
#   RANDOMISED="--randomise --no-backdrop" bash scripts/experiments/transfer_pilot.sh   # the (b) arm's flags
#
# Resumable: a complete training set is kept, a finished model skipped, an interrupted one resumed.
set -euo pipefail
cd "$(dirname "$0")/../.."
PV=${VENV:-.venv}/bin/pvbench
STEPS=${STEPS:-2000}
COUNT=${COUNT:-1600}
TEST_COUNT=${TEST_COUNT:-60}
ROOT=${ROOT:-workspace/transfer}
mkdir -p "$ROOT/protocols"
for arm in plain randomised; do
  data="$ROOT/datasets/duck-train-$arm"
  flags=()
  if [ "$arm" = plain ] && [ -n "${DATA_PLAIN:-}" ]; then data=$DATA_PLAIN; fi
  [ "$arm" = randomised ] && read -r -a flags <<< "${RANDOMISED:---randomise}"
  echo "== $(date -u +%T) $arm: training set $data"
  "$PV" render --objects duck --occlusion 0:0.6 --split train --count "$COUNT" --out "$data" --workers 2 --no-check "${flags[@]}"
  ws="$ROOT/$arm"
  mkdir -p "$ws/models"
  [ -e "$ws/protocols" ] || ln -s ../protocols "$ws/protocols"  # both arms score the same test images
  out="$ws/models/pvnet-duck-cpu"
  again=()
  [ -f "$out/checkpoint.pt" ] && again=(--resume)
  echo "== $(date -u +%T) $arm: pvnet, $STEPS steps"
  "$PV" train --variant pvnet --objects duck --data "$data" --profile cpu --steps "$STEPS" --out "$out" --no-progress "${again[@]}"
  echo "== $(date -u +%T) $arm: evaluate on every protocol"
  PVBENCH_WORKSPACE=$ws "$PV" evaluate --objects duck --models pvnet-duck-cpu --count "$TEST_COUNT" --no-oracle --workers 2
  PVBENCH_WORKSPACE=$ws "$PV" tables --quiet
done
echo "== $(date -u +%T) done"
