#!/bin/bash
# v22's sources with the drawn-speed logs at 30% (v22: 15% left the plans on the speed logs' val
# split at PDMS 0.42, the default 0.38): does a larger share teach curves at other speeds?
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
mkdir -p runs/v23
cp runs/v22/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v23/
$PY -m training.train --run runs/v23 --stage 3 --steps 300 3000 1500 --mix 0.35 0 0 0 0.25 0.1 0.3 --full-noise 0.5 --out runs/v23/checkpoint
$PY -m training.evaluate --checkpoint runs/v23/checkpoint --logs data/logs --run runs/v23 --out runs/v23/eval_val8 --split val --closed-loop-seeds 8 --skip schedulers world surprise lane_response braking --policies model
echo PIPELINE_DONE
