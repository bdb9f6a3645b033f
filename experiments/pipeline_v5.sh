#!/bin/bash
# DAgger iteration 2: v4's own driving on further training seeds; stage 3 again from v4's stage 2
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
$PY -m training.dagger --checkpoint runs/v4/checkpoint --out data/dagger/v4 --episodes 15 --first-seed 40 --workers 2
mkdir -p runs/v5
cp runs/v4/vq.safetensors runs/v4/vq_eval.json runs/v4/stage1.safetensors runs/v4/stage2.safetensors runs/v4/scenes_train.npz runs/v5/
$PY -m training.dataset --logs data/dagger/v4 --run runs/v5 --splits train --append
$PY -m training.train --run runs/v5 --stage 3 --steps 300 1500 1200 --mix 0.6 0.2 0.2 --out runs/v5/checkpoint
$PY -m training.evaluate --checkpoint runs/v5/checkpoint --logs data/logs --run runs/v5 --out runs/v5/eval --closed-loop-seeds 4
