#!/bin/bash
# The scenes' action labels made again with the tokenizer that fits the nearest path within the
# grid where the exact accelerations leave it (7599 of 29456 train scenes: 19% of the logs', nearly
# every fork); then stage 2 again from v2's stage 2 (5000 steps, fresh cosine) on the logs and both
# DAgger rounds' forks (v8: the default's driving, v9: v8's), mix 0.6/0.2/0.2; stage 3 (1500 steps)
# on the same mix; the validation closed loop, the model alone
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
# done before: cp runs/v9/scenes_train.npz runs/v2/{vq.safetensors,vq_eval.json,stage1.safetensors} runs/v10/
# and python -m training.dataset --run runs/v10 --splits train --relabel
$PY -m training.train --run runs/v10 --stage 2 --steps 300 5000 1500 --init runs/v2/stage2.safetensors --mix 0.6 0.2 0.2
$PY -m training.train --run runs/v10 --stage 3 --steps 300 5000 1500 --mix 0.6 0.2 0.2 --out runs/v10/checkpoint
$PY -m training.evaluate --checkpoint runs/v10/checkpoint --logs data/logs --run runs/v10 --out runs/v10/eval_val --split val --skip schedulers world surprise --policies model
