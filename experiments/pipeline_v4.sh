#!/bin/bash
# DAgger iteration 1: the v2 default's own driving, forked to the expert; stage 2 and 3 go on from v2
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
mkdir -p runs/v4
cp runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v4/
$PY -m training.evaluate --checkpoint runs/v2/checkpoint --logs data/logs --run runs/v2 --out runs/v2/eval4 --closed-loop-seeds 4 --skip schedulers world surprise > runs/v2_eval4.log 2>&1 &
$PY -m training.dataset --logs data/logs data/dagger/v2 --run runs/v4 --splits train
wait
$PY -m training.train --run runs/v4 --stage 2 --steps 300 1500 1200 --init runs/v2/stage2.safetensors --mix 0.65 0.35
$PY -m training.train --run runs/v4 --stage 3 --steps 300 1500 1200 --mix 0.65 0.35 --out runs/v4/checkpoint
$PY -m training.evaluate --checkpoint runs/v4/checkpoint --logs data/logs --run runs/v4 --out runs/v4/eval --closed-loop-seeds 4
