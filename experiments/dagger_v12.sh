#!/bin/bash
# DAgger round 3: the default drives new training seeds; every 0.5 s the expert is forked and keeps
# the lane nearest the car (--keep-lane: no MOBIL lane change), so the labels are the way back to
# the lane's centre and heading from the model's small drifts, not a change into the next lane
cd "$(dirname "$0")/.."
export SDL_VIDEODRIVER=offscreen
.venv/bin/python -m training.dagger --checkpoint checkpoints/default --out data/dagger/v12 --episodes 24 --first-seed 300 --fork-every 0.5 --keep-lane --workers 2
