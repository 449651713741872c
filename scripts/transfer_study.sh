#!/usr/bin/env bash
# The transfer study: does training on randomised images carry over to the robot protocols (MuJoCo
# renders of other scenes, the stand-in for the real-world gap)? One `pvnet` per training arm, the same
# object, image count and steps, each scored on the same test images of every protocol, then the table
# (python -m pvbench.benchmark.transfer): per arm and protocol the 2D-projection rate, the robot
# protocols relative to the arm's own `lm` rate, and `lm` against the plain arm's.
#
# Each arm's poses are the recipe's: for the `cpu` profile the rotation search after PnP (REFINE=search,
# rows 'pvnet:search'; the table is built from them), as in scripts/benchmark_cpu.sh; PnP's own poses are
# scored beside them (rows 'pvnet'). REFINE=none scores PnP's poses only (the table then reads them).
#
# Arms (the floating layout unless named):
#   plain           the object scene's defaults
#   randomised      --randomise: every randomisation
#   no-lights no-shadows no-ambient no-materials no-textures no-effects no-distractors no-backdrop
#                   every randomisation but that one (the leave-one-out ablation)
#   tabletop        --randomise --layout tabletop: objects dropped onto a textured plane, cameras on a shell
#                   (25 images per drop, as BOP's: COUNT / 25 scenes)
#   mixed           half the images plain (seed 1, poses of their own), half randomised (the randomised arm's
#                   first COUNT / 2), pooled: the same count, both looks
#   ARM+negatives   ARM's training set, trained with --background-crops NEGATIVES (0.2 unless set): a share of
#                   the crops centred anywhere in the image, negatives for the whole-image pass
#   ARM+colour      ARM's training set, trained with --colour-aug COLOUR (0.8 unless set): a share of the
#                   samples given a strong colour jitter; ARM+negatives+colour both
#
#   bash scripts/transfer_study.sh                                   # every arm, 3,000 steps (the committed arms')
#   ARMS=plain,randomised STEPS=1200 bash scripts/transfer_study.sh  # two arms, a short budget
#   DATA_PLAIN=workspace/cpu-benchmark/datasets/duck-train ARMS=plain,no-backdrop STEPS=1200 bash scripts/transfer_study.sh
#   DATA_PLAIN=workspace/cpu-benchmark/datasets/duck-train ARMS=no-distractors KEEP=docs/runs/transfer bash scripts/transfer_study.sh
#   PROFILE=tiny COUNT=16 TEST_COUNT=2 STEPS=20 ARMS=plain,no-effects ROOT=/tmp/t bash scripts/transfer_study.sh   # smoke run
#   DRY_RUN=1 ARMS=plain+colour,randomised+negatives+colour bash scripts/transfer_study.sh   # each arm's flags; runs nothing
#
# KEEP=DIR also keeps each scored arm's per-target rows, compact (numbers to 4 digits, no poses), in
# DIR/ARM-OBJECT.csv.gz (docs/runs/transfer for the real run, committed), so that arms scored in other
# workspaces table together: python -m pvbench.benchmark.transfer ROOT plain=FILE randomised=FILE ...
#
# Resumable: a complete training set is kept, a finished model skipped, an interrupted one resumed, an
# interrupted evaluation continues with the units it finished (evaluate --resume), and
# an arm already scored is not scored again (delete its results/ to re-score it).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PV="$VENV/bin/pvbench"
PY="$VENV/bin/python"
ALL_ARMS="plain,randomised,no-lights,no-shadows,no-ambient,no-materials,no-textures,no-effects,no-distractors,no-backdrop,tabletop,mixed"
ARMS=${ARMS:-$ALL_ARMS}
OBJECT=${OBJECT:-duck}
PROFILE=${PROFILE:-cpu}
# the length of the committed arms (docs/runs/transfer), 3,000 steps, for the cpu profile, so that an arm
# added later tables with them; STEPS=7000 for the profile's own length (then score every arm at it)
if [ "$PROFILE" = cpu ]; then STEPS=${STEPS:-3000}; else STEPS=${STEPS:-}; fi  # empty: the profile's own
COUNT=${COUNT:-1600}
TEST_COUNT=${TEST_COUNT:-60}
ROOT=${ROOT:-workspace/transfer}
if [ "$PROFILE" = cpu ]; then REFINE=${REFINE:-search}; else REFINE=${REFINE:-none}; fi
METHOD=pvnet; [ "$REFINE" != none ] && METHOD="pvnet:$REFINE"

arm_flags() {
  case "$1" in
    plain) echo "" ;;
    randomised) echo "--randomise" ;;
    no-lights) echo "--randomise --lights 1:3 --light-kinds directional" ;;
    no-shadows) echo "--randomise --no-shadows" ;;
    no-ambient) echo "--randomise --ambient flat" ;;
    no-materials) echo "--randomise --materials fixed" ;;
    no-textures) echo "--randomise --textures none" ;;
    no-effects) echo "--randomise --effects none" ;;
    no-distractors) echo "--randomise --distractor-count 0" ;;
    no-backdrop) echo "--randomise --no-backdrop" ;;
    tabletop) echo "--randomise --layout tabletop" ;;
    mixed) echo "--randomise" ;;  # its randomised half's; the other half has the plain arm's
    *) return 1 ;;
  esac
}
train_flags() {  # the trainings after ARM+, '+'-separated (randomised+negatives+colour)
  local out="" t
  for t in ${1//+/ }; do
    case "$t" in
      negatives) out="$out --background-crops ${NEGATIVES:-0.2}" ;;
      colour) out="$out --colour-aug ${COLOUR:-0.8}" ;;
      *) return 1 ;;
    esac
  done
  echo "${out# }"
}
training() { [[ $1 == *+* ]] && echo "${1#*+}" || echo ""; }
for arm in ${ARMS//,/ }; do
  arm_flags "${arm%%+*}" > /dev/null || { echo "ARMS: unknown arm '$arm'; expected some of $ALL_ARMS" >&2; exit 2; }
  train_flags "$(training "$arm")" > /dev/null \
    || { echo "ARMS: unknown training '+$(training "$arm")' of arm '$arm'; expected +negatives, +colour or both" >&2; exit 2; }
done
if [ -n "${DRY_RUN:-}" ]; then  # each arm's render and training flags, and nothing run
  for arm in ${ARMS//,/ }; do
    f=$(arm_flags "${arm%%+*}"); t=$(train_flags "$(training "$arm")")
    if [ "${arm%%+*}" = mixed ]; then
      echo "$arm: render $OBJECT --seed 1 --count $((COUNT / 2)), $OBJECT $f --count $((COUNT / 2)); train pvnet on both${STEPS:+ --steps $STEPS}${t:+ $t}"
    else
      echo "$arm: render $OBJECT${f:+ $f}; train pvnet${STEPS:+ --steps $STEPS}${t:+ $t}"
    fi
  done
  exit 0
fi

mkdir -p "$ROOT/protocols"
for arm in ${ARMS//,/ }; do
  base=${arm%%+*}  # the training set's arm (ARM+negatives trains on ARM's images)
  read -r -a flags <<< "$(arm_flags "$base")"
  read -r -a tflags <<< "$(train_flags "$(training "$arm")")"
  count=$COUNT
  data="$ROOT/datasets/$OBJECT-train-$base"
  if [ "$base" = plain ] && [ -n "${DATA_PLAIN:-}" ]; then data=$DATA_PLAIN; fi
  data_args=()
  if [ "$base" = mixed ]; then  # the plain half first, then the randomised half below
    count=$((COUNT / 2))
    data="$ROOT/datasets/$OBJECT-train-randomised-half"
    half="$ROOT/datasets/$OBJECT-train-plain-half"
    echo "== $(date -u +%T) $arm: training set $half (the defaults, seed 1, $count images)"
    "$PV" render --objects "$OBJECT" --occlusion 0:0.6 --split train --count "$count" --seed 1 --out "$half" \
      --workers 2 --no-check
    data_args=(--data "$half")
  fi
  data_args+=(--data "$data")
  echo "== $(date -u +%T) $arm: training set $data (${flags[*]:-the defaults}, $count images)"
  "$PV" render --objects "$OBJECT" --occlusion 0:0.6 --split train --count "$count" --out "$data" --workers 2 \
    --no-check "${flags[@]}"
  ws="$ROOT/$arm"
  mkdir -p "$ws/models"
  [ -e "$ws/protocols" ] || ln -s ../protocols "$ws/protocols"  # every arm scores the same test images
  out="$ws/models/pvnet-$OBJECT-$PROFILE"
  again=()
  [ -f "$out/checkpoint.pt" ] && again=(--resume)
  echo "== $(date -u +%T) $arm: pvnet${STEPS:+, $STEPS steps}${tflags[*]:+ (${tflags[*]})}"
  "$PV" train --variant pvnet --objects "$OBJECT" "${data_args[@]}" --profile "$PROFILE" ${STEPS:+--steps "$STEPS"} \
    --out "$out" --no-progress "${tflags[@]}" "${again[@]}"
  if [ -f "$ws/results/results.csv" ]; then
    echo "== $(date -u +%T) $arm: already scored ($ws/results)"
  else
    echo "== $(date -u +%T) $arm: evaluate on every protocol"
    PVBENCH_WORKSPACE=$ws "$PV" evaluate --objects "$OBJECT" --models "pvnet-$OBJECT-$PROFILE" --count "$TEST_COUNT" \
      --no-oracle --workers 2 --refine "$REFINE" --resume
    PVBENCH_WORKSPACE=$ws "$PV" tables --quiet
  fi
  if [ -n "${KEEP:-}" ]; then
    mkdir -p "$KEEP"
    "$PY" -c 'import sys; from pvbench.benchmark.results import read_results, write_results
write_results(sys.argv[2], read_results(sys.argv[1]), compact=True)' "$ws/results/results.csv" "$KEEP/$arm-$OBJECT.csv.gz"
    echo "== $(date -u +%T) $arm: its rows -> $KEEP/$arm-$OBJECT.csv.gz"
  fi
done
echo "== $(date -u +%T) the table: $ROOT/transfer.md, $ROOT/transfer.csv"
# shellcheck disable=SC2086
"$PY" -m pvbench.benchmark.transfer "$ROOT" ${ARMS//,/ } --method "$METHOD" --csv "$ROOT/transfer.csv" | tee "$ROOT/transfer.md"
