#!/bin/bash
# stage 2 again from v2's stage 2 (full weights, not LoRA) with the drawn-speed logs at 20%, the
# braking-lead logs at 10%, the offsets at 20% and --full-noise 0.5, then stage 3 with the same
# mix: in stage 3 alone the drawn speeds did not teach the curves' sideways acceleration to follow
# the speed (v22, v23). Resumable: run it again and each stage goes on from its saved state.
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
mkdir -p runs/v24
[ -f runs/v24/scenes_train.npz ] || cp runs/v23/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v24/
OPTS="--mix 0.5 0 0 0 0.2 0.1 0.2 --full-noise 0.5"
[ -f runs/v24/stage2.safetensors ] || $PY -m training.train --run runs/v24 --stage 2 --steps 300 3000 1500 --init runs/v2/stage2.safetensors $OPTS
[ -f runs/v24/checkpoint/MANIFEST.json ] || $PY -m training.train --run runs/v24 --stage 3 --steps 300 3000 1500 $OPTS --out runs/v24/checkpoint
$PY -m training.evaluate --checkpoint runs/v24/checkpoint --logs data/logs --run runs/v24 --out runs/v24/eval_val8 --split val --closed-loop-seeds 8 --skip schedulers world surprise lane_response --policies model
echo PIPELINE_DONE
