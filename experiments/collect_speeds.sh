#!/bin/bash
# the roundabout and racetrack experts at speeds drawn per episode (the plans' sideways
# acceleration did not change with the speed: curvature went as 1/v^2)
cd "$(dirname "$0")/.."
export SDL_VIDEODRIVER=offscreen
.venv/bin/python -m training.collect --out data/speeds --episodes 48 --first-seed 700 --speed-range 3.5 8.5 --scenarios roundabout --workers 2
.venv/bin/python -m training.collect --out data/speeds --episodes 48 --first-seed 700 --speed-range 3.5 7.5 --scenarios racetrack --workers 2
echo COLLECT_DONE
