#!/bin/bash
# the validation closed loop over 8 seeds per scenario (48 episodes), the default (v14) and v15
cd "$(dirname "$0")/.."
export SDL_VIDEODRIVER=offscreen
for v in v14 v15; do
  .venv/bin/python -m training.evaluate --checkpoint runs/$v/checkpoint --logs data/logs --run runs/$v --out runs/$v/eval_val8 --split val --closed-loop-seeds 8 --skip schedulers world surprise lane_response braking --policies model
done
echo PIPELINE_DONE
