#!/bin/bash
# DAgger round 1 again, on-road forks only, as policy fine-tuning (stage 3) on v2's stage 2
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
mkdir -p data/dagger/v2-onroad/train runs/v6
# the on-road forks of data/dagger/v2 (the ego's raster cell drivable at the takeover): what
# `training.dagger` now keeps by default
$PY - <<'PYEOF'
import glob, json, os, numpy as np
kept = 0
for f in sorted(glob.glob("data/dagger/v2/train/*.npz")):
    with np.load(f) as z:
        m = json.loads(str(z["meta"]))
        r = np.unpackbits(z["drivable"][2])[: m["raster_nx"] * m["raster_ny"]].reshape(m["raster_nx"], m["raster_ny"])
    if r[int(-m["raster_x0"] / m["raster_res"]), int(-m["raster_y0"] / m["raster_res"])]:
        dst = "data/dagger/v2-onroad/train/" + os.path.basename(f)
        if not os.path.exists(dst):
            os.link(f, dst)
        kept += 1
print("on-road forks", kept)
z = np.load("runs/v4/scenes_train.npz")
keep = z["source"] == 0  # the data/logs part: what dataset --logs data/logs builds
out = {k: (z[k][keep] if k != "sources" else z[k][:1]) for k in z.files}
np.savez("runs/v6/scenes_train.npz", **out)
print("logs scenes", int(keep.sum()))
PYEOF
cp runs/v2/vq.safetensors runs/v2/vq_eval.json runs/v2/stage1.safetensors runs/v2/stage2.safetensors runs/v6/
$PY -m training.dataset --logs data/dagger/v2-onroad --run runs/v6 --splits train --append
$PY -m training.train --run runs/v6 --stage 3 --steps 300 3000 1200 --mix 0.8 0.2 --out runs/v6/checkpoint
$PY -m training.evaluate --checkpoint runs/v6/checkpoint --logs data/logs --run runs/v6 --out runs/v6/eval --closed-loop-seeds 4
