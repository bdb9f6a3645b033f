#!/bin/bash
# the default again on the test split, the closed loop with the controller that follows each plan
# from the car's real pose, and the expert_plans policy
cd "$(dirname "$0")/.."
while pgrep -f pipeline_v8.sh > /dev/null; do sleep 15; done
.venv/bin/python -m training.evaluate --checkpoint checkpoints/default --logs data/logs --run runs/v2 --out runs/v2/eval5
