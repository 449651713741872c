#!/usr/bin/env bash
# The docking study's models, resumable: a training set of the recovery module
# rendered in the robot scenes (what the cabin camera sees: COUNT images per
# environment, occlusion 0-0.6, the module 0.5 to 3 m away: the episodes start
# 1 to 3 m from it and close in; and NEAR_COUNT close views, 0.4 to 1 m, up to
# 0.7 of the module outside the image, the border's share counted in the
# occlusion of 0-0.8: the last metre of an approach, where the module
# overflows the view), the `cpu` profile's pvnet, pvnet-vc (its last
# layer, as the first paper trains it) and cos-pvnet on it, then the docking
# study (scripts/dock_benchmark.sh) with the three models beside truth, oracle
# and none. A finished dataset or model is kept, an interrupted one resumed.
#
#   bash scripts/dock_models.sh                      # about 2.5 hours on 2 cores
#   COUNT=8 NEAR_COUNT=4 PROFILE=tiny STEPS=30 VC_STEPS=10 EPISODES=1 ENVS=land NOISES=0.2 TIME_LIMIT=10 \
#     PVBENCH_WORKSPACE=/tmp/d bash scripts/dock_models.sh     # a smoke run of the script (minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PV="$VENV/bin/pvbench"
export PVBENCH_WORKSPACE=${PVBENCH_WORKSPACE:-workspace}
COUNT=${COUNT:-600}
DISTANCE=${DISTANCE:-0.5:3.0}
PROFILE=${PROFILE:-cpu}
VC_STEPS=${VC_STEPS:-1500}
# pvnet's and cos-pvnet's steps: for the cpu profile those of the committed study's models (3,000 and 2,400,
# the 30 minutes of a CPU without native bf16); empty: the profile's own (a smoke run sets fewer)
if [ "$PROFILE" = cpu ]; then STEPS=${STEPS:-3000}; COS_STEPS=${COS_STEPS:-2400}
else STEPS=${STEPS:-}; COS_STEPS=${COS_STEPS:-$STEPS}; fi
NEAR_COUNT=${NEAR_COUNT:-300}   # 0: the first study's models, without close views (names without -near)
DATA="$PVBENCH_WORKSPACE/datasets/dock-robot"
MODELS_DIR="$PVBENCH_WORKSPACE/models"
TAG=dock; [ "$NEAR_COUNT" != 0 ] && TAG=dock-near

# a dataset per environment (the robot scene renders one environment per folder), pooled for training
parts=()
i=0
for env in land surface underwater; do
  out="$DATA-$env"
  "$PV" render --scene robot --env "$env" --models dock --objects dock --occlusion 0:0.6 --split train \
    --distance "$DISTANCE" --count "$COUNT" --seed "$(( i + 7 ))" --out "$out" --workers 2 --no-check
  parts+=("$out")
  if [ "$NEAR_COUNT" != 0 ]; then
    "$PV" render --scene robot --env "$env" --models dock --objects dock --occlusion 0:0.8 --split train \
      --distance 0.4:1.0 --truncation 0.7 --count "$NEAR_COUNT" --seed "$(( i + 17 ))" \
      --out "$PVBENCH_WORKSPACE/datasets/dock-near-$env" --workers 2 --no-check
    parts+=("$PVBENCH_WORKSPACE/datasets/dock-near-$env")
  fi
  i=$(( i + 1 ))
done

train() {  # train OUT ARGS...
  local out=$1; shift
  local again=()
  [ -f "$out/checkpoint.pt" ] && again=(--resume)
  "$PV" train "$@" --objects dock --profile "$PROFILE" --out "$out" --no-progress "${again[@]}"
}
data_args=()
for p in "${parts[@]}"; do data_args+=(--data "$p"); done
train "$MODELS_DIR/pvnet-$TAG-$PROFILE" --variant pvnet "${data_args[@]}" ${STEPS:+--steps "$STEPS"}
train "$MODELS_DIR/pvnet-vc-$TAG-$PROFILE" --variant pvnet-vc "${data_args[@]}" --strategy vc-head \
  --init-from "$MODELS_DIR/pvnet-$TAG-$PROFILE" --steps "$VC_STEPS"
# the study of the first two before the longest training, so that a stopped run has their rows
MODELS="$MODELS_DIR/pvnet-$TAG-$PROFILE,$MODELS_DIR/pvnet-vc-$TAG-$PROFILE" \
  EPISODES=${EPISODES:-30} bash scripts/dock_benchmark.sh
train "$MODELS_DIR/cos-pvnet-$TAG-$PROFILE" --variant cos-pvnet "${data_args[@]}" ${COS_STEPS:+--steps "$COS_STEPS"}
MODELS="$MODELS_DIR/pvnet-$TAG-$PROFILE,$MODELS_DIR/pvnet-vc-$TAG-$PROFILE,$MODELS_DIR/cos-pvnet-$TAG-$PROFILE" \
  EPISODES=${EPISODES:-30} bash scripts/dock_benchmark.sh
