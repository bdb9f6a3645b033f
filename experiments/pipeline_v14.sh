#!/bin/bash
# v13's data and mix, with half of the policy task's rows fully corrupted (--full-noise 0.5): the
# state plan() starts from, which the causal-suffix corruption with a uniform gamma gives in 1 of 40
# rows for the first token; stage 3 (1500 steps) from v2's stage 2; the validation closed loop
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
mkdir -p runs/v14
cp runs/v13/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v14/
$PY -m training.train --run runs/v14 --stage 3 --steps 300 3000 1500 --mix 0.6 0 0 0 0.4 --full-noise 0.5 --out runs/v14/checkpoint
$PY -m training.evaluate --checkpoint runs/v14/checkpoint --logs data/logs --run runs/v14 --out runs/v14/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
