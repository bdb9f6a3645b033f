"""The decision head's scene term learns what a frame shows: the other cars and the road
(``model_core.scene_head``), from the simulator's own positions and drivable area.

    python -m training.scene --init checkpoints/default --states data/outcomes --out runs/scene/checkpoint

The settings and their defaults: ``configs.SceneConfig``. States: ``training.outcomes states``
(the default at the wheel, the scorer's privileged view of every replan). Labels per state, on the
token grid of the current frame (``scene_labels``): a car's centre in a cell (its offset from the
cell's centre, its velocity against the ego's, from the simulator's positions 0.1 s apart) and the
drivable area (the scorer's raster, grown as it judges, at the centres of each cell's
``ROAD_SUBCELLS`` x ``ROAD_SUBCELLS`` sub-cells). The net reads the context frames' token
embeddings (``path_head.frame_grid``, computed once per state) and is fitted by Adam on the binary
cross-entropy of cars and road (a car's cell weighted ``car_weight``: cars' centres lie in
about 1.6 of 128 cells a state, and unweighted the head finds half of them), with the smooth L1
of a car's centre and velocity in the cells that hold one; the backbone and every other head stay
as they are. The states' encodings and outcomes are kept per root (``state_cache.cache_file``, in ``cache``) for a
fit again with other settings.

Reported on the validation states (``report``): the cars' cell AUROC, precision and recall at
``CAR_THRESHOLD`` (recall also by scenario), their centre and velocity errors (beside every car
taken at the ego's velocity), the road's AUROC and accuracy; and the served decision's agreement with the oracle
(``outcomes.agreement``) with the term and without it. The checkpoint: the initial model with the
scene head (``ModelConfig.decision_scene_head``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from model_core import WorldActionModel, load_checkpoint, save_checkpoint
from model_core.geometry import DT
from model_core.scene_head import (
    CAR_THRESHOLD,
    ROAD_SUBCELLS,
    VELOCITY_SCALE,
    SceneHead,
    SceneReading,
    cell_centres,
)

from .configs import SceneConfig, add_flags, from_flags
from .decision_heads import all_logits, initial_path_head, path_logits, scene_terms, state_points
from .grpo.states import State
from .outcomes import agreement, agreement_by_scenario, cached_outcomes, informative, scenario_of, state_speed
from .scoring import _on_raster
from .state_cache import backbone_digest, cached_encodings, joined, states_by_root
from .world_metrics import auroc

MAX_CAR_SPEED_MPS = 50.0  # a label's velocity above this is another car's row (``scene_labels``)


@dataclasses.dataclass
class SceneLabels:
    car: Tensor  # (B, gh, gw) 1 where a car's centre lies in the cell
    offset: Tensor  # (B, gh, gw, 2) that centre from the cell's, m
    velocity: Tensor  # (B, gh, gw, 2) its velocity against the ego's (v_ego, 0), m/s; NaN where not known
    road: Tensor  # (B, gh * S, gw * S) the drivable area at the sub-cells' centres

    def rows(self, j) -> SceneLabels:
        return SceneLabels(self.car[j], self.offset[j], self.velocity[j], self.road[j])


def scene_labels(cfg, states: list[State]) -> SceneLabels:
    """Each state's labels (``SceneLabels``) from its scorer's view at t = 0 (``State.scoring``):
    the other cars seen at 0 and 0.1 s, the drivable raster."""
    gh, gw = cfg.grid_hw
    S = ROAD_SUBCELLS
    centres = cell_centres(cfg).numpy()  # (gh, gw, 2)
    cell = cfg.patch_size / cfg.camera_px_per_m
    sub = (np.arange(S) + 0.5) / S - 0.5  # the sub-cells' centres in cells from the cell's centre
    # the sub-cells' centres (gh * S, gw * S, 2), row 0 the frame's top
    x = (centres[0, :, 0][:, None] + cell * sub[None, :]).reshape(-1)
    y = (centres[:, 0, 1][:, None] - cell * sub[None, :]).reshape(-1)
    road_xy = np.stack(np.broadcast_arrays(x[None, :], y[:, None]), -1)
    out = SceneLabels(
        torch.zeros(len(states), gh, gw),
        torch.zeros(len(states), gh, gw, 2),
        torch.zeros(len(states), gh, gw, 2),
        torch.zeros(len(states), gh * S, gw * S),
    )
    x0, y0 = centres[0, 0, 0] - cell / 2, centres[0, 0, 1] + cell / 2  # the grid's top-left corner
    for i, s in enumerate(states):
        a = s.scoring.agents
        speed = state_speed(s)
        for k in np.flatnonzero(~np.isnan(a[0, :, 0]) & ~np.isnan(a[1, :, 0])):
            c, r = int(np.floor((a[0, k, 0] - x0) / cell)), int(np.floor((y0 - a[0, k, 1]) / cell))
            if 0 <= r < gh and 0 <= c < gw:
                out.car[i, r, c] = 1.0
                out.offset[i, r, c] = torch.from_numpy(a[0, k, :2] - centres[r, c])
                v = (a[1, k, :2] - a[0, k, :2]) / DT
                # an agent's row may hold another car 0.1 s later (about 1% of the cars): no velocity
                known = np.hypot(*v) <= MAX_CAR_SPEED_MPS
                out.velocity[i, r, c] = torch.tensor([v[0] - speed, v[1]] if known else [np.nan, np.nan])
        out.road[i] = torch.from_numpy(_on_raster(road_xy, s.scoring).astype(np.float32))
    return out


def loss(head: SceneHead, frames: Tensor, speeds: Tensor, y: SceneLabels, car_weight: float) -> Tensor:
    r = head.read(frames, speeds)
    total = F.binary_cross_entropy_with_logits(r.car_logit, y.car, pos_weight=torch.tensor(car_weight))
    total = total + F.binary_cross_entropy_with_logits(r.road_logit, y.road)
    m = y.car > 0
    if m.any():
        centres = cell_centres(head.cfg, r.car_xy.device)
        total = total + F.smooth_l1_loss((r.car_xy - centres)[m], y.offset[m])
    m = m & y.velocity.isfinite().all(-1)
    if m.any():
        ego = torch.stack([speeds, torch.zeros_like(speeds)], -1)[:, None, None].expand_as(r.car_velocity)
        total = total + F.smooth_l1_loss((r.car_velocity - ego)[m] / VELOCITY_SCALE, y.velocity[m] / VELOCITY_SCALE)
    return total


def read_all(head: SceneHead, frames: Tensor, speeds: Tensor, batch: int = 128) -> SceneReading:
    with torch.no_grad():
        parts = [head.read(frames[k : k + batch], speeds[k : k + batch]) for k in range(0, len(frames), batch)]
    return SceneReading(*(torch.cat([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(SceneReading)))


def report(head: SceneHead, frames: Tensor, speeds: Tensor, y: SceneLabels, states: list[State]) -> dict:
    """Perception on ``states`` with labels ``y`` (the module's docstring)."""
    r = read_all(head, frames, speeds)
    m = y.car > 0
    mv = m & y.velocity.isfinite().all(-1)
    found = torch.sigmoid(r.car_logit) > CAR_THRESHOLD
    names = np.array([scenario_of(s) for s in states])
    hits, cars = (found & m).sum((1, 2)).numpy(), m.sum((1, 2)).numpy()
    centres = cell_centres(head.cfg)
    ego = torch.stack([speeds, torch.zeros_like(speeds)], -1)[:, None, None].expand_as(r.car_velocity)
    return {
        "cars_per_state": float(m.sum((1, 2)).float().mean()),
        "car_cell_auroc": auroc(r.car_logit.flatten().numpy(), m.flatten().numpy()),
        "car_precision": float((found & m).sum() / max(1, int(found.sum()))),
        "car_recall": float((found & m).sum() / max(1, int(m.sum()))),
        "car_recall_by_scenario": {
            sc: float(hits[names == sc].sum() / max(1, cars[names == sc].sum())) for sc in sorted(set(names))
        },
        "car_centre_error_median_m": float((r.car_xy - centres)[m].sub(y.offset[m]).norm(dim=-1).median()),
        "car_velocity_error_median_mps": float((r.car_velocity - ego)[mv].sub(y.velocity[mv]).norm(dim=-1).median()),
        "car_velocity_error_at_ego_velocity_mps": float(y.velocity[mv].norm(dim=-1).median()),
        "road_auroc": auroc(r.road_logit.flatten().numpy(), (y.road > 0.5).flatten().numpy()),
        "road_accuracy": float(((r.road_logit > 0) == (y.road > 0.5)).float().mean()),
    }


def fit(args: SceneConfig) -> None:
    torch.manual_seed(0)
    engine = load_checkpoint(args.init)
    cfg = dataclasses.replace(engine.cfg, decision_scene_head=True, scene_head_layers=args.layers)
    run = Path(args.out).parent
    run.mkdir(parents=True, exist_ok=True)
    data, weights, cache = {}, backbone_digest(engine), Path(args.cache or run)
    for split in ("train", "val"):
        by_root = states_by_root(args.states, split)
        states = joined(by_root)
        H, frames = cached_encodings(engine, by_root, split, weights, cache)
        speeds = torch.tensor([state_speed(s) for s in states])
        data[split] = (by_root, H, frames, speeds, scene_labels(cfg, states))
    _, _, frames, speeds, y = data["train"]
    head = SceneHead(cfg)
    opt = torch.optim.Adam(head.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=max(2, args.steps), pct_start=0.1)
    g = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    for step in range(1, args.steps + 1):
        j = torch.randint(0, len(frames), (args.batch,), generator=g)
        value = loss(head, frames[j], speeds[j], y.rows(j), args.car_weight)
        opt.zero_grad()
        value.backward()
        opt.step()
        sched.step()
        if step % max(1, args.steps // 10) == 0:
            print(f"step {step}: loss {value.item():.4f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    head.eval()
    dtype = engine.model.decision_head.weight.dtype
    head = head.to(dtype).float()  # as the checkpoint will hold it
    result = {"steps": args.steps, "lr": args.lr, "batch": args.batch, "layers": args.layers}
    result["car_weight"] = args.car_weight
    for split, (by_root, H, frames, speeds, y) in data.items():
        result[split] = report(head, frames, speeds, y, joined(by_root))
        result[split] |= served_agreement(engine, head, by_root, H, frames, speeds, cache, split, args.workers)
        print(split, json.dumps(result[split]), flush=True)
    model = engine.model
    model.scene_head = head.to(device=model.decision_head.weight.device, dtype=dtype)
    model.cfg = cfg
    save_checkpoint(model, args.out, dtype=torch.bfloat16, card={**engine.card, "scene_head": result})
    (run / "scene.json").write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


def served_agreement(
    engine: WorldActionModel,
    head: SceneHead,
    by_root: dict[str, list[State]],
    H: Tensor,
    frames: Tensor,
    speeds: Tensor,
    cache: Path,
    split: str,
    workers: int,
) -> dict:
    """The served decision's agreement with the oracle (``outcomes.agreement``) without the scene
    term and with it, over the states (``state_cache.states_by_root``) that carry a preference, and by
    scenario with it; the outcomes kept in ``cache`` (``outcomes.cached_outcomes``)."""
    states = joined(by_root)
    R, _ = cached_outcomes(engine, engine.decisions, by_root, split, cache, workers or os.cpu_count() or 1)
    keep = np.flatnonzero(informative(R))
    features = (H, frames, state_points(engine.decisions, speeds))
    weight = engine.model.decision_head.weight.float().cpu()
    own = all_logits(initial_path_head(engine), weight, path_logits(features), keep)
    served = own + scene_terms(head, engine.decisions, frames[keep], speeds[keep])
    return {
        "states_with_a_preference": len(keep),
        "agreement_without": agreement(own, R[keep]),
        "agreement": agreement(served, R[keep]),
        "agreement_by_scenario": agreement_by_scenario(served, R[keep], [states[i] for i in keep]),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(ap, SceneConfig)
    fit(from_flags(SceneConfig, ap.parse_args(argv)))


if __name__ == "__main__":
    main()
