#!/usr/bin/env bash
# Hash what a fixed set of commands writes, to show a change leaves datasets and tables byte-identical.
#
#   bash scripts/experiments/digest.sh OUT [RESULTS_CSV]     # then: diff OLD/digest.txt OUT/digest.txt
#
# Renders an object-scene set (duck + cat, every occluder kind, train + test), a second config
# (ape + glue, 320x240, seed 5, one per image) and the robot scene on land, on the surface and under
# water; with RESULTS_CSV also builds the tables from a copy of that results file. Run it before and
# after a change (with the same RESULTS_CSV) and compare the digests.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=$1; RESULTS=${2:-}
PV="${VENV:-.venv}/bin/pvbench"
rm -rf "$OUT"; mkdir -p "$OUT"
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl} PVBENCH_WORKSPACE="$OUT/ws"
"$PV" render --objects duck,cat --occlusion 0.2:0.6 --occluders objects,primitives,patches --count 4 \
  --split train,test --out "$OUT/obj" --no-check > /dev/null
"$PV" render --objects ape,glue --occlusion 0.3 --one-per-image --count 3 --split test --size 320x240 --seed 5 \
  --out "$OUT/obj2" --no-check > /dev/null
for env in land surface underwater; do
  "$PV" render --scene robot --env $env --objects duck --occlusion 0.3 --count 2 --split test \
    --out "$OUT/robot-$env" --no-check > /dev/null
done
if [ -n "$RESULTS" ]; then
  mkdir -p "$OUT/tables"; cp "$RESULTS" "$OUT/tables/results.csv"
  "$PV" tables --results "$OUT/tables/results.csv" --quiet > /dev/null
fi
(cd "$OUT" && find obj obj2 robot-* tables -type f -print0 2>/dev/null | sort -z | xargs -0 sha256sum > digest.txt)
wc -l "$OUT/digest.txt"
