#!/usr/bin/env bash
# The benchmark run behind docs/results.md, on this machine's CPU, resumable:
# for each object and training seed, the `cpu` profile's models
#   pvnet                    the baseline
#   pvnet-vc                 the first paper's training: the last layer of that pvnet, VC_STEPS steps
#   pvnet+vc-head            the control: the same last-layer steps for pvnet itself
#   cos-pvnet                the second paper's network
# then `pvbench evaluate` of the part's models on every protocol (each filtering variant also voted
# with the plain filter: pvnet-vc/plain, cos-pvnet/plain; and each model's poses as PnP gives them, with
# the contour fit's translation (rows labelled ':contour'), with the joint fit's rotation and
# translation (rows ':joint') and with the rotation search after it (REFINE=search, the default for `cpu`,
# rows ':search'; REFINE=joint scores the first three only, REFINE=contour the first two)) and `pvbench tables`.
#
#   bash scripts/benchmark_cpu.sh                       # everything (several hours on 2 cores)
#   PARTS=duck:0 bash scripts/benchmark_cpu.sh          # one part: duck, seed 0 (80-90 minutes here)
#   PARTS=duck:1,duck:2,cat:0 bash scripts/benchmark_cpu.sh
#   PROFILE=tiny TRAIN_COUNT=24 TEST_COUNT=4 VC_STEPS=20 STEPS=40 PVBENCH_WORKSPACE=/tmp/b bash scripts/benchmark_cpu.sh
#                                                       # a smoke run of the script (minutes)
#   STEPS=3000 PVBENCH_WORKSPACE=workspace/cpu3000-benchmark PARTS=duck:0 bash scripts/benchmark_cpu.sh
#                                                       # pvnet at 3,000 steps, cos-pvnet at 2,400: the 30
#                                                       # minutes of a 2-core CPU without native bf16 (its
#                                                       # parts and headline stay in that workspace's results/)
#   DRY_RUN=1 STEPS=3000 bash scripts/benchmark_cpu.sh   # the resolved plan (steps, where rows go); runs nothing
#   VARIANTS=cos-pvnet PARTS=duck:0,duck:1 bash scripts/benchmark_cpu.sh
#                                                       # (re)train and re-score only these models; the
#                                                       # other rows of the results, the oracle's too, are kept
#
# The evaluation runs each (protocol, model) pair and the oracle as a task of a local Ray instance on
# EVAL_WORKERS CPUs when Ray is installed (pip install 'pvbench[ray]'; the same poses as one process, two
# pairs at once, as the pose refinement is single-threaded), else in this process (EVAL_EXECUTOR=local).
#
# Parts are object:seed; the default is the seeds 0, 1, 2 of duck and seed 0 of cat. Each part's rows
# (per target, compact: numbers to 4 digits, no poses; under 1 MB) are kept in PARTS_DIR/OBJECT-seedSEED.csv.gz
# (docs/runs/cpu for the real run, committed),
# and the headline figures are tabled from every part file there, so parts that ran in other workspaces,
# on other days or machines, count together (a part re-run replaces its file; delete a stale one).
# A finished model is skipped and an interrupted one resumed (--resume), and an
# interrupted evaluation keeps the units it finished (evaluate --resume), so
# re-running a command continues it; a model folder trained with other
# settings stops the run with the differences named (delete it to retrain).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PV="$VENV/bin/pvbench"
export PVBENCH_WORKSPACE=${PVBENCH_WORKSPACE:-workspace/cpu-benchmark}
PARTS=${PARTS:-duck:0,duck:1,duck:2,cat:0}
TRAIN_COUNT=${TRAIN_COUNT:-1600}
TEST_COUNT=${TEST_COUNT:-60}
VC_STEPS=${VC_STEPS:-1500}
STEPS=${STEPS:-}          # pvnet's steps; empty: the profile's own (a smoke run sets fewer)
# cos-pvnet's: the profile gives it 0.8 of pvnet's (its speed, so that both train for about the same time);
# with STEPS set, 0.8 x STEPS unless COS_STEPS says otherwise
if [ -n "$STEPS" ]; then COS_STEPS=${COS_STEPS:-$(( STEPS * 4 / 5 ))}; else COS_STEPS=${COS_STEPS:-}; fi
PROFILE=${PROFILE:-cpu}   # tiny: a smoke run of the script itself
# the pose refinement scored beside PnP's poses: the rotation search (and its stages: joint, contour) for
# the cpu profile's two-stage models
if [ "$PROFILE" = cpu ]; then REFINE=${REFINE:-search}; else REFINE=${REFINE:-none}; fi
if "$VENV/bin/python" -c "import ray" 2>/dev/null; then EVAL_EXECUTOR=${EVAL_EXECUTOR:-ray}; else EVAL_EXECUTOR=${EVAL_EXECUTOR:-local}; fi
EVAL_WORKERS=${EVAL_WORKERS:-2}
ALL_VARIANTS="pvnet,pvnet-vc,pvnet+vc-head,cos-pvnet"
VARIANTS=${VARIANTS:-$ALL_VARIANTS}
for v in ${VARIANTS//,/ }; do
  case ",$ALL_VARIANTS," in *",$v,"*) ;; *) echo "VARIANTS: unknown model '$v'; expected some of $ALL_VARIANTS" >&2; exit 2;; esac
done
wanted() { case ",$VARIANTS," in *",$1,"*) return 0;; *) return 1;; esac; }
# the committed figures are the cpu profile's at its own lengths: a run of the profile (STEPS and COS_STEPS
# unset) writes docs/, any other keeps its parts and headline in its workspace unless PARTS_DIR / HEADLINE
# say otherwise (so that a run at other lengths never mixes with, or replaces, the committed parts)
if [ "$PROFILE" = cpu ] && [ -z "$STEPS$COS_STEPS" ]; then committed=1; else committed=0; fi
# the headline figures (pvbench tables --headline): docs/results.csv for the real run
if [ $committed = 1 ]; then HEADLINE=${HEADLINE:-docs/results.csv}; else HEADLINE=${HEADLINE:-$PVBENCH_WORKSPACE/results/headline-copy.csv}; fi
# each part's rows, one file per part: the headline figures are tabled from every part found there
if [ $committed = 1 ]; then PARTS_DIR=${PARTS_DIR:-docs/runs/cpu}; else PARTS_DIR=${PARTS_DIR:-$PVBENCH_WORKSPACE/results/parts}; fi
MODELS="$PVBENCH_WORKSPACE/models"
if [ -n "${DRY_RUN:-}" ]; then  # the resolved plan, and nothing run
  echo "profile $PROFILE; pvnet steps ${STEPS:-profile default}; cos-pvnet steps ${COS_STEPS:-profile default}; pvnet-vc $VC_STEPS"
  echo "parts $PARTS; variants $VARIANTS; models $MODELS"
  echo "part rows -> $PARTS_DIR; headline -> $HEADLINE"
  exit 0
fi
start=$(date +%s)
log() { echo "== $(date -u +%T) ($(( ($(date +%s) - start) / 60 )) min) $*"; }

# train OUT ARGS...: a new model, or --resume of the one in OUT (a finished one: nothing to do)
train() {
  local out=$1; shift
  local again=()
  [ -f "$out/checkpoint.pt" ] && again=(--resume)
  "$PV" train "$@" --profile "$PROFILE" --out "$out" --no-progress "${again[@]}"
}

for part in ${PARTS//,/ }; do
  obj=${part%%:*}; seed=${part##*:}
  sfx=""; [ "$seed" != 0 ] && sfx="-seed$seed"
  data="$PVBENCH_WORKSPACE/datasets/$obj-train"
  log "$obj seed $seed: training set ($TRAIN_COUNT images, occlusion 0:0.6, every occluder kind; kept when complete)"
  "$PV" render --objects "$obj" --occlusion 0:0.6 --split train --count "$TRAIN_COUNT" --out "$data" --workers 2 --no-check
  common=(--objects "$obj" --data "$data" --seed "$seed")
  # the last-layer models start from pvnet: it is trained (or found finished) whenever one of them is wanted
  if wanted pvnet || wanted pvnet-vc || wanted pvnet+vc-head; then
    log "$obj seed $seed: pvnet"
    train "$MODELS/pvnet-$obj-$PROFILE$sfx" --variant pvnet "${common[@]}" ${STEPS:+--steps "$STEPS"}
  fi
  if wanted pvnet-vc; then
    log "$obj seed $seed: pvnet-vc (last layer of that pvnet, $VC_STEPS steps)"
    train "$MODELS/pvnet-vc-$obj-$PROFILE$sfx" --variant pvnet-vc "${common[@]}" --strategy vc-head \
      --init-from "$MODELS/pvnet-$obj-$PROFILE$sfx" --steps "$VC_STEPS"
  fi
  if wanted pvnet+vc-head; then
    log "$obj seed $seed: pvnet+vc-head (the control: the same last-layer steps for pvnet)"
    train "$MODELS/pvnet+vc-head-$obj-$PROFILE$sfx" --variant pvnet "${common[@]}" --strategy vc-head \
      --init-from "$MODELS/pvnet-$obj-$PROFILE$sfx" --steps "$VC_STEPS"
  fi
  if wanted cos-pvnet; then
    log "$obj seed $seed: cos-pvnet"
    train "$MODELS/cos-pvnet-$obj-$PROFILE$sfx" --variant cos-pvnet "${common[@]}" ${COS_STEPS:+--steps "$COS_STEPS"}
  fi
  log "$obj seed $seed: evaluate $VARIANTS on every protocol ($TEST_COUNT images each; other rows kept)"
  names=""
  for v in ${VARIANTS//,/ }; do names="$names${names:+,}$v-$obj-$PROFILE$sfx"; done
  oracle=()
  [ "$VARIANTS" != "$ALL_VARIANTS" ] && oracle=(--no-oracle)  # a partial re-score keeps the oracle's rows
  "$PV" evaluate --objects "$obj" --models "$names" --count "$TEST_COUNT" --rerender --refine "$REFINE" "${oracle[@]}" --resume \
    --executor "$EVAL_EXECUTOR" --workers "$EVAL_WORKERS"
  "$PV" tables --quiet
  # the part's rows (its models' and the oracle's on its object), kept apart so that parts run on other days
  # or machines make the headline figures together
  # (every variant's: a partial re-score keeps the others' rows)
  mkdir -p "$PARTS_DIR"
  part_models=""
  for v in ${ALL_VARIANTS//,/ }; do part_models="$part_models${part_models:+,}$v-$obj-$PROFILE$sfx"; done
  "$VENV/bin/python" - "$PVBENCH_WORKSPACE/results/results.csv" "$PARTS_DIR/$obj-seed$seed.csv.gz" "$obj" "$part_models" <<'EOF'
import sys
from pvbench.benchmark.results import read_results, write_results
src, dst, obj, names = sys.argv[1:]
df = read_results(src)
write_results(dst, df[(df["object"] == obj) & df["model"].isin(names.split(",") + ["oracle"])], compact=True)
EOF
  log "$part: its rows -> $PARTS_DIR/$obj-seed$seed.csv.gz"
  "$PV" tables --quiet --results "$PARTS_DIR"/*.csv.gz --out "$PVBENCH_WORKSPACE/results/all-parts" --headline "$HEADLINE"
  log "$part done"
done
log "total"
