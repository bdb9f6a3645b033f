#!/bin/bash
# The keep-lane forks (runs/dagger_v12.sh) added to runs/v10's relabelled scenes (logs, v8 and v9
# forks); stage 3 (1500 steps) from v2's stage 2, half of the batches from the logs, half from the
# keep-lane forks (none from v8/v9, whose labels are MOBIL lane changes as often as a way back);
# the validation closed loop, the model alone
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
while pgrep -f "dagger_v12.sh" > /dev/null; do sleep 15; done
mkdir -p runs/v12
cp runs/v10/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v12/
$PY -m training.dataset --logs data/dagger/v12 --run runs/v12 --splits train --append
$PY -m training.train --run runs/v12 --stage 3 --steps 300 3000 1500 --mix 0.5 0 0 0.5 --out runs/v12/checkpoint
$PY -m training.evaluate --checkpoint runs/v12/checkpoint --logs data/logs --run runs/v12 --out runs/v12/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
