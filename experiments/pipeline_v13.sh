#!/bin/bash
# Lane-offset logs (training/offsets.py: the expert's way back from a car carried 1 s along a line
# up to 1.5 m and 0.05 rad off its lane) added to runs/v12's scenes; stage 3 (1500 steps) from v2's
# stage 2 with 60% of the batches from the logs and 40% from the offset logs; the validation
# closed loop, the model alone
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
$PY -m training.offsets --out data/offsets --episodes 24 --first-seed 400 --every 1.0 --workers 2
mkdir -p runs/v13
cp runs/v12/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v13/
$PY -m training.dataset --logs data/offsets --run runs/v13 --splits train --append
$PY -m training.train --run runs/v13 --stage 3 --steps 300 3000 1500 --mix 0.6 0 0 0 0.4 --out runs/v13/checkpoint
$PY -m training.evaluate --checkpoint runs/v13/checkpoint --logs data/logs --run runs/v13 --out runs/v13/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
