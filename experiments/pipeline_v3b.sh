#!/bin/bash
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
echo "== collect gentle pushes $(date)"
$PY -m training.collect --out data/logs --episodes 20 --first-seed 100 --perturb --push-scale 0.3 --workers 2
mkdir -p runs/v3
cp runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/vq.jsonl runs/v2/stage1.safetensors runs/v2/stage1.jsonl runs/v2/stage2.safetensors runs/v2/stage2.jsonl runs/v3/
python3 -c "import json; r=json.load(open('runs/v2/train_report.json')); r.pop('stage3'); json.dump(r, open('runs/v3/train_report.json','w'), indent=1)"
echo "== dataset $(date)"
$PY -m training.dataset --logs data/logs --run runs/v3 --splits train
echo "== train $(date)"
$PY -m training.train --run runs/v3 --stage 3 --steps 300 3000 1200 --out runs/v3/checkpoint
echo "== evaluate $(date)"
$PY -m training.evaluate --checkpoint runs/v3/checkpoint --logs data/logs --run runs/v3 --out runs/v3/eval
echo "PIPELINE_DONE $(date)"
