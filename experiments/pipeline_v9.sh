#!/bin/bash
# after DAgger round 2 (runs/dagger_v9.sh): the default's evaluation with the new closed loop,
# then stage 3 (1500 steps) on v2's stage 2 with the logs at half of the scenes and each round's
# forks at a quarter
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
while pgrep -f "training.dagger --checkpoint runs/v8/checkpoint" > /dev/null; do sleep 15; done
$PY -m training.evaluate --checkpoint checkpoints/default --logs data/logs --run runs/v2 --out runs/v2/eval5 > runs/v2_eval5.log 2>&1
mkdir -p runs/v9
cp runs/v8/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v9/
$PY -m training.dataset --logs data/dagger/v9 --run runs/v9 --splits train --append
$PY -m training.train --run runs/v9 --stage 3 --steps 300 3000 1500 --mix 0.5 0.25 0.25 --out runs/v9/checkpoint
$PY /tmp/diag/closed.py runs/v9/checkpoint 1,11,21,31 2 > runs/v9_val_closed.log 2>&1
