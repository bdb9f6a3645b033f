#!/bin/bash
# The default's stage 3 again (1200 steps on the logs alone, from v2's stage 2) on relabelled scenes
# (runs/v10's, the fitting tokenizer): what the labels alone change; then the validation closed loop
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
cp runs/v10/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v11/
$PY -m training.train --run runs/v11 --stage 3 --steps 300 3000 1200 --mix 1 0 0 --out runs/v11/checkpoint
$PY -m training.evaluate --checkpoint runs/v11/checkpoint --logs data/logs --run runs/v11 --out runs/v11/eval_val --split val --skip schedulers world surprise --policies model
