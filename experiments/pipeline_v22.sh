#!/bin/bash
# v21's recipe with a seventh source at 15%: the roundabout and racetrack experts at speeds drawn
# per episode (collect --speed-range, seeds 700-747; the plans' sideways acceleration did not
# change with the car's speed, so a slower car planned a tighter curve)
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
while ! grep -q COLLECT_DONE runs/collect_speeds.log 2>/dev/null; do sleep 15; done
mkdir -p runs/v22
cp runs/v21/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v22/
$PY -m training.dataset --logs data/speeds --run runs/v22 --splits train --append
$PY -m training.train --run runs/v22 --stage 3 --steps 300 3000 1500 --mix 0.4 0 0 0 0.25 0.2 0.15 --full-noise 0.5 --out runs/v22/checkpoint
$PY -m training.evaluate --checkpoint runs/v22/checkpoint --logs data/logs --run runs/v22 --out runs/v22/eval_val8 --split val --closed-loop-seeds 8 --skip schedulers world surprise lane_response --policies model
echo PIPELINE_DONE
