#!/bin/bash
# v14's stage 3 with the DAgger forks of earlier rounds back in (they were collected before
# --full-noise, when the plans barely answered the car's state): 50% logs, 10% each of the v8, v9
# and v12 forks, 20% lane-offset logs, --full-noise 0.5
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
mkdir -p runs/v17
cp runs/v14/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v17/
$PY -m training.train --run runs/v17 --stage 3 --steps 300 3000 1500 --mix 0.5 0.1 0.1 0.1 0.2 --full-noise 0.5 --out runs/v17/checkpoint
$PY -m training.evaluate --checkpoint runs/v17/checkpoint --logs data/logs --run runs/v17 --out runs/v17/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
