#!/bin/bash
# DAgger round 4, the first on a model trained with --full-noise (whose plans answer the car's
# state): $1 drives 144 new training episodes (seeds 500-523), the MOBIL expert forked every 0.5 s;
# the forks appended to v14's scenes as a sixth source; stage 3 from v2's stage 2 with them
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
CKPT=$1
MIX=${2:-"0.5 0 0 0 0.2 0.3"}
$PY -m training.dagger --checkpoint $CKPT --out data/dagger/v20 --episodes 24 --first-seed 500 --fork-every 0.5 --workers 2
mkdir -p runs/v20
cp runs/v14/scenes_train.npz runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v20/
$PY -m training.dataset --logs data/dagger/v20 --run runs/v20 --splits train --append
$PY -m training.train --run runs/v20 --stage 3 --steps 300 3000 1500 --mix $MIX --full-noise 0.5 --out runs/v20/checkpoint
$PY -m training.evaluate --checkpoint runs/v20/checkpoint --logs data/logs --run runs/v20 --out runs/v20/eval_val --split val --skip schedulers world surprise --policies model
echo PIPELINE_DONE
