#!/usr/bin/env bash
# The real benchmark run behind docs/results.md: the `cpu` training profile,
# every variant, every protocol, on this machine's CPU. Objects one after the
# other (OBJECTS=duck,cat); tables are rewritten after each object.
#
#   bash scripts/benchmark_cpu.sh            # duck and cat
#   OBJECTS=duck bash scripts/benchmark_cpu.sh
#
# Re-running it redoes the run: data of the same settings is reused, data an
# older pvbench rendered with other settings is rendered again, models are
# retrained (--overwrite / --rerender replace only pvbench's own folders).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PV="$VENV/bin/pvbench"
export PVBENCH_WORKSPACE=${PVBENCH_WORKSPACE:-workspace/cpu-benchmark}
OBJECTS=${OBJECTS:-duck,cat}
TRAIN_COUNT=${TRAIN_COUNT:-1600}
TEST_COUNT=${TEST_COUNT:-60}
VC_STEPS=${VC_STEPS:-1500}
start=$(date +%s)
for obj in ${OBJECTS//,/ }; do
  data="$PVBENCH_WORKSPACE/datasets/$obj-train"
  echo "== $(date -u +%T) render $TRAIN_COUNT training images of $obj (occlusion 0:0.6, all occluder kinds)"
  "$PV" render --objects "$obj" --occlusion 0:0.6 --split train --count "$TRAIN_COUNT" --out "$data" --workers 2 --no-check --overwrite
  echo "== $(date -u +%T) train pvnet ($obj, cpu profile)"
  "$PV" train --variant pvnet --objects "$obj" --profile cpu --data "$data" --no-progress --overwrite
  echo "== $(date -u +%T) train pvnet-vc ($obj): the first paper's strategy, from the trained pvnet, last layer only"
  "$PV" train --variant pvnet-vc --objects "$obj" --profile cpu --data "$data" --strategy vc-head \
    --init-from "$PVBENCH_WORKSPACE/models/pvnet-$obj-cpu" --steps "$VC_STEPS" --no-progress --overwrite
  echo "== $(date -u +%T) train cos-pvnet ($obj, cpu profile)"
  "$PV" train --variant cos-pvnet --objects "$obj" --profile cpu --data "$data" --no-progress --overwrite
  echo "== $(date -u +%T) evaluate $obj on every protocol ($TEST_COUNT images each)"
  "$PV" evaluate --objects "$obj" --count "$TEST_COUNT" --rerender
  "$PV" tables --quiet
  echo "== $(date -u +%T) $obj done, $(( ($(date +%s) - start) / 60 )) min so far"
done
echo "== total $(( ($(date +%s) - start) / 60 )) min"
