#!/bin/bash
# on-road forks at half of the scenes, stage 3 (1500 steps) on v2's stage 2; scenes as runs/v6
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
$PY -m training.train --run runs/v7 --stage 3 --steps 300 3000 1500 --mix 0.5 0.5 --out runs/v7/checkpoint
$PY /tmp/diag/opts.py runs/v7/checkpoint 1,11,21,31 default > runs/v7_val_closed.log 2>&1
$PY -m training.evaluate --checkpoint runs/v7/checkpoint --logs data/logs --run runs/v7 --out runs/v7/eval
