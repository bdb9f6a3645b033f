#!/bin/bash
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
while pgrep -f "training.collect" >/dev/null; do sleep 10; done
echo "== collect perturbed $(date)"
$PY -m training.collect --out data/logs --episodes 20 --first-seed 80 --perturb --workers 2
mkdir -p runs/v2
cp runs/default/vq.safetensors runs/default/vq_eval.json runs/default/vq.jsonl runs/default/stage1.safetensors runs/default/stage1.jsonl runs/v2/
python3 -c "import json; r=json.load(open('runs/default/train_report.json')); json.dump({'stage1': r['stage1']}, open('runs/v2/train_report.json','w'), indent=1)"
echo "== dataset $(date)"
$PY -m training.dataset --logs data/logs --run runs/v2
echo "== train $(date)"
$PY -m training.train --run runs/v2 --stage 2 --steps 300 4000 1500
$PY -m training.train --run runs/v2 --stage 3 --steps 300 4000 1500 --out runs/v2/checkpoint
echo "== evaluate $(date)"
$PY -m training.evaluate --checkpoint runs/v2/checkpoint --logs data/logs --run runs/v2 --out runs/v2/eval
echo "PIPELINE_DONE $(date)"
