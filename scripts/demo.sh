#!/usr/bin/env bash
# The demo: pvbench's whole chain on a small profile (about 10 minutes on 2 CPU cores):
# render duck and cat 40% occluded, train every variant (tiny profile), evaluate
# on the unoccluded and occluded protocols, print the tables. Re-running it
# redoes it: data of the same settings is reused, data an older pvbench made
# with other settings is rendered again (--overwrite / --rerender replace only
# pvbench's own folders), and the models are retrained.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PV="$VENV/bin/pvbench"
export PVBENCH_WORKSPACE=${PVBENCH_WORKSPACE:-workspace/demo}
DATA="$PVBENCH_WORKSPACE/datasets/duck-cat-occ0.4"
start=$(date +%s)
echo "== pvbench render: duck and cat in every image, each 40% occluded (60 training images)"
"$PV" render --objects duck,cat --occlusion 0.4 --split train --count 60 --out "$DATA" \
  --overwrite --preview "$PVBENCH_WORKSPACE/preview.png"
for variant in pvnet pvnet-vc cos-pvnet; do
  for obj in duck cat; do
    echo "== pvbench train --variant $variant --objects $obj --profile tiny"
    # pvnet-vc as its paper trains it: the last layer of the trained pvnet
    head=()
    [ "$variant" = pvnet-vc ] && head=(--strategy vc-head --init-from "$PVBENCH_WORKSPACE/models/pvnet-$obj-tiny")
    "$PV" train --variant "$variant" --objects "$obj" --profile tiny --data "$DATA" --no-progress --overwrite "${head[@]}"
  done
done
echo "== pvbench evaluate: protocols lm (unoccluded) and lmo (occluded), 10 test images per object, plus the oracle"
"$PV" evaluate --protocols lm,lmo --count 10 --rerender
echo "== pvbench tables"
"$PV" tables
echo "== done in $(( $(date +%s) - start )) s. The tiny profile only shows the chain working; for real figures"
echo "   see docs/results.md (scripts/benchmark_cpu.sh). Preview of the data: $PVBENCH_WORKSPACE/preview.png"
