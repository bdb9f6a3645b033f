#!/bin/bash
# v14's recipe with a sixth source at 25%: logs where the car ahead brakes now and then
# (collect --lead-brake) and the expert keeps a 0.6-1.5 s time gap (--headway), seeds 600-647 of
# the four highway and merge scenarios (the highway collisions are rear-end: a lead car closing at
# 5-7 m/s 17-19 m ahead, which the IDM's wide gaps never give the logs)
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
while ! grep -q "^done:" runs/collect_leadbrake.log 2>/dev/null; do sleep 15; done
mkdir -p runs/v21
cp runs/v14/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v21/
$PY -m training.dataset --logs data/leadbrake --run runs/v21 --splits train --append
$PY -m training.train --run runs/v21 --stage 3 --steps 300 3000 1500 --mix 0.45 0 0 0 0.3 0.25 --full-noise 0.5 --out runs/v21/checkpoint
$PY -m training.evaluate --checkpoint runs/v21/checkpoint --logs data/logs --run runs/v21 --out runs/v21/eval_val8 --split val --closed-loop-seeds 8 --skip schedulers world surprise lane_response --policies model
echo PIPELINE_DONE
