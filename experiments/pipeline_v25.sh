#!/bin/bash
# v21's recipe (lead-brake logs, offsets, --full-noise 0.5; stage 3 from v2's stage 2) with the
# DAgger forks of runs/dagger_v20.sh at 10% in place of that share of the lead-brake logs: at 20%
# (v20) they stopped every collision at 58% of the expert's speed; a small share, to find what
# speed a smaller dose keeps. Waits for pipeline_v24's screen (two torch jobs thrash 2 cores; as
# run it waited on pgrep, which let it start while that screen was still running, 7 min together).
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export SDL_VIDEODRIVER=offscreen
while [ ! -f runs/v24/eval_val8/report.json ]; do sleep 20; done
mkdir -p runs/v25
[ -f runs/v25/stage2.safetensors ] || cp runs/v2/stage2.safetensors runs/v25/
# runs/v25/scenes_train.npz: runs/v23's scenes with data/dagger/v20 appended (dataset --append)
OPTS="--mix 0.45 0 0 0 0.3 0.15 0 0.1 --full-noise 0.5"
[ -f runs/v25/checkpoint/MANIFEST.json ] || $PY -m training.train --run runs/v25 --stage 3 --steps 300 3000 1500 $OPTS --out runs/v25/checkpoint
$PY -m training.evaluate --checkpoint runs/v25/checkpoint --logs data/logs --run runs/v25 --out runs/v25/eval_val8 --split val --closed-loop-seeds 8 --skip schedulers world surprise lane_response --policies model
echo PIPELINE_DONE
