#!/bin/bash
# v14's stage 3 without the lane-offset logs: the logs alone, --full-noise 0.5 (what each change brings)
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
mkdir -p runs/v15
cp runs/v14/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v15/
$PY -m training.train --run runs/v15 --stage 3 --steps 300 3000 1500 --mix 1 0 0 0 0 --full-noise 0.5 --out runs/v15/checkpoint
$PY -m training.evaluate --checkpoint runs/v15/checkpoint --logs data/logs --run runs/v15 --out runs/v15/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
