#!/usr/bin/env bash
# The docking study behind docs/results.md ("Closed loop: docking"), resumable:
# for each environment, 20 episodes (seed 0) of
#   truth                 the simulator's pose (the controller's upper bound)
#   truth --pose-noise F  F = 0.1, 0.2, 0.3, 0.5 of the module's diameter (ADD)
#   oracle                voting and PnP on each frame's true mask and field
#   none                  no estimate (the floor)
#   MODELS                every trained model folder listed (comma-separated), if any
# then the tables and the plot (results/dock/). A run whose episodes are all in
# results/dock/episodes.csv already is skipped, so re-running continues.
#
#   bash scripts/dock_benchmark.sh
#   ENVS=land EPISODES=4 PVBENCH_WORKSPACE=/tmp/d bash scripts/dock_benchmark.sh   # a smoke run
#   (TIME_LIMIT: simulated seconds per episode, 60; a shorter limit is another task, for smoke runs only)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PV="$VENV/bin/pvbench"
export PVBENCH_WORKSPACE=${PVBENCH_WORKSPACE:-workspace}
ENVS=${ENVS:-land,surface,underwater}
EPISODES=${EPISODES:-20}
NOISES=${NOISES:-0.1,0.2,0.3,0.5}
MODELS=${MODELS:-}
WORKERS=${WORKERS:-2}
TIME_LIMIT=${TIME_LIMIT:-60}
EPISODES_CSV="$PVBENCH_WORKSPACE/results/dock/episodes.csv"

# done ENV ESTIMATOR_LABEL: whether every episode of that run is in the results file
done_already() {
  [ -f "$EPISODES_CSV" ] || return 1
  "$VENV/bin/python" - "$EPISODES_CSV" "$1" "$2" "$EPISODES" <<'EOF'
import sys, pandas as pd
df = pd.read_csv(sys.argv[1])
n = ((df["env"] == sys.argv[2]) & (df["estimator"] == sys.argv[3]) & (df["seed"] == 0)).sum()
sys.exit(0 if n >= int(sys.argv[4]) else 1)
EOF
}

run() {  # run ENV LABEL ARGS...
  local env=$1 label=$2; shift 2
  if done_already "$env" "$label"; then echo "== $env $label: done"; return; fi
  echo "== $env $label"
  "$PV" task dock --env "$env" --episodes "$EPISODES" --seed 0 --workers "$WORKERS" --time-limit "$TIME_LIMIT" "$@"
}

for env in ${ENVS//,/ }; do
  run "$env" truth --estimator truth
  for f in ${NOISES//,/ }; do
    run "$env" "truth+noise$f" --estimator truth --pose-noise "$f"
  done
  run "$env" oracle --estimator oracle
  run "$env" none --estimator none
  for m in ${MODELS//,/ }; do
    label=$("$VENV/bin/python" -c "import sys; from pvbench.pvnet.predict import Predictor; p = Predictor(sys.argv[1], device='cpu'); print(f'{p.label}:' + __import__('pathlib').Path(sys.argv[1]).name)" "$m")
    run "$env" "$label" --estimator "$m"
  done
done
echo "tables: $PVBENCH_WORKSPACE/results/dock/dock.md"
