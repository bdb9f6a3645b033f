#!/bin/bash
# DAgger round from the default with the controller that follows each plan from the car's real
# pose (runs/dagger_v8.sh): its forks at half of the scenes, stage 3 (1500 steps) on v2's stage 2
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
while pgrep -f "training.dagger --checkpoint checkpoints/default --out data/dagger/v8" > /dev/null; do sleep 20; done
mkdir -p runs/v8
$PY - <<'PYEOF'
import numpy as np
z = np.load("runs/v6/scenes_train.npz")
keep = z["source"] == 0  # the data/logs part: what dataset --logs data/logs builds
np.savez("runs/v8/scenes_train.npz", **{k: (z[k][keep] if k != "sources" else z[k][:1]) for k in z.files})
print("logs scenes", int(keep.sum()))
PYEOF
cp runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v8/
$PY -m training.dataset --logs data/dagger/v8 --run runs/v8 --splits train --append
$PY -m training.train --run runs/v8 --stage 3 --steps 300 3000 1500 --mix 0.5 0.5 --out runs/v8/checkpoint
$PY /tmp/diag/closed.py runs/v8/checkpoint 1,11,21,31 2 > runs/v8_val_closed.log 2>&1
