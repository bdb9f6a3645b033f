#!/bin/bash
# v14 with the lane-offset logs at a fifth of the batches (v14: 40%, v15: none)
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
mkdir -p runs/v16
cp runs/v14/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v16/
$PY -m training.train --run runs/v16 --stage 3 --steps 300 3000 1500 --mix 0.8 0 0 0 0.2 --full-noise 0.5 --out runs/v16/checkpoint
$PY -m training.evaluate --checkpoint runs/v16/checkpoint --logs data/logs --run runs/v16 --out runs/v16/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
