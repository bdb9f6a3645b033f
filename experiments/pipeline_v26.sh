#!/bin/bash
# the default's stage 2 (runs/v24) with stage 3 on twice its share of lane-offset logs (40%, as
# runs/v14 had; logs 40%, lead brakes 10%, drawn speeds 10%): does more of the way back to the
# lane's centre keep the car on the road once the stage 2 below it has seen all the sources?
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
mkdir -p runs/v26
for f in scenes_train.npz vq.safetensors vq_eval.json stage1.safetensors stage2.safetensors; do
  [ -e runs/v26/$f ] || ln -s ../v24/$f runs/v26/$f
done
OPTS="--mix 0.4 0 0 0 0.4 0.1 0.1 --full-noise 0.5"
[ -f runs/v26/checkpoint/MANIFEST.json ] || $PY -m training.train --run runs/v26 --stage 3 --steps 300 3000 1500 $OPTS --out runs/v26/checkpoint
$PY -m training.evaluate --checkpoint runs/v26/checkpoint --logs data/logs --run runs/v26 --out runs/v26/eval_val8 --split val --closed-loop-seeds 8 --skip schedulers world surprise lane_response --policies model
echo PIPELINE_DONE
