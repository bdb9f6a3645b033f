#!/bin/bash
# v14's recipe with the braking scenes (mean below -0.5 m/s^2 over 4 s: 2.7% of the logs' training
# scenes) drawn six times as often within each source (--brake-weight 6): the model held its speed
# behind a closing lead car (val highways and merge: the logs brake at -0.93 m/s^2 on average in
# those scenes, its plans at -0.42, correlation 0.08)
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
while ! grep -q PIPELINE_DONE runs/pipeline_v16.log 2>/dev/null; do sleep 20; done
mkdir -p runs/v18
cp runs/v14/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v18/
$PY -m training.train --run runs/v18 --stage 3 --steps 300 3000 1500 --mix 0.6 0 0 0 0.4 --full-noise 0.5 --brake-weight 6 --out runs/v18/checkpoint
$PY -m training.evaluate --checkpoint runs/v18/checkpoint --logs data/logs --run runs/v18 --out runs/v18/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
