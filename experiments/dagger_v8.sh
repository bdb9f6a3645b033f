#!/bin/bash
# DAgger round from the default, driving with the controller that follows each plan from the car's
# real pose (the earlier rounds drove with the one that followed it from the plan's own poses)
cd "$(dirname "$0")/.."
.venv/bin/python -m training.dagger --checkpoint checkpoints/default --out data/dagger/v8 --episodes 30 --workers 2
