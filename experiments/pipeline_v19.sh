#!/bin/bash
# stage 2 again from v2's stage 2 for 3000 steps (its policy task had seen about half an epoch of
# scenes), now with v14's mix and --full-noise 0.5 (and --brake-weight $1), then v14's stage 3
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
BW=${1:-1}
mkdir -p runs/v19
cp runs/v14/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v19/
OPTS="--mix 0.6 0 0 0 0.4 --full-noise 0.5 --brake-weight $BW"
$PY -m training.train --run runs/v19 --stage 2 --steps 300 3000 1500 --init runs/v2/stage2.safetensors $OPTS
$PY -m training.train --run runs/v19 --stage 3 --steps 300 3000 1500 $OPTS --out runs/v19/checkpoint
$PY -m training.evaluate --checkpoint runs/v19/checkpoint --logs data/logs --run runs/v19 --out runs/v19/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
