#!/bin/bash
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
echo "== collect racetrack $(date)"
$PY -m training.collect --out data/logs --episodes 80 --scenarios racetrack --workers 2
$PY -m training.collect --out data/logs --episodes 20 --first-seed 80 --perturb --scenarios racetrack --workers 2
rm -rf runs/v2/scenes_* runs/v2/stage2* runs/v2/stage3* runs/v2/checkpoint runs/v2/eval
python3 -c "import json; r=json.load(open('runs/default/train_report.json')); json.dump({'stage1': r['stage1']}, open('runs/v2/train_report.json','w'), indent=1)"
echo "== dataset $(date)"
$PY -m training.dataset --logs data/logs --run runs/v2
echo "== train $(date)"
$PY -m training.train --run runs/v2 --stage 2 --steps 300 3000 1200
$PY -m training.train --run runs/v2 --stage 3 --steps 300 3000 1200 --out runs/v2/checkpoint
echo "== evaluate $(date)"
$PY -m training.evaluate --checkpoint runs/v2/checkpoint --logs data/logs --run runs/v2 --out runs/v2/eval
echo "PIPELINE_DONE $(date)"
