#!/usr/bin/env bash
# usage: ablate.sh NAME [train args...]   (trains on duck-train, scores lm/lmo two-stage)
set -u
cd /work/main
name=$1; shift
out=workspace/exp/models/$name
mkdir -p workspace/exp/models
t0=$(date +%s)
.venv/bin/pvbench train --variant pvnet --objects duck --profile cpu --data workspace/exp/duck-train --out $out --overwrite --no-progress "$@" > workspace/exp/models/$name.train.log 2>&1
t1=$(date +%s)
.venv/bin/python scripts/experiments/score_sets.py $out workspace/exp/duck-lm workspace/exp/duck-lmo > workspace/exp/models/$name.score.jsonl 2>&1
echo "{\"name\": \"$name\", \"args\": \"$*\", \"train_s\": $((t1-t0)), \"eval_s\": $(( $(date +%s)-t1 ))}" >> workspace/exp/models/$name.score.jsonl
tail -1 $out/train_log.jsonl >> workspace/exp/models/$name.score.jsonl
