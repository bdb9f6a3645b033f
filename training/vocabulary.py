"""Path primitives from the expert's own driving: curvature profiles clustered from its 4 s paths.

    python -m training.vocabulary --out recipes/path-profiles.json --episodes 8

The expert (IDM + MOBIL) drives training seeds of every scenario; at every step its next 4 s of
positions become one path, whose direction of travel theta(sigma) along the fraction sigma of its
length S is fitted by a cubic without a constant term (least squares over the 40 poses), so the
path's curvature kappa(sigma) = theta'(sigma) / S is a quadratic: a ring's entry, its arc and its
exit, a lane change's S. Each path is that curvature at ``PROFILE_POINTS`` evenly spaced fractions.
The profiles are clustered by k-means into the vocabulary's ``n_lateral`` path primitives, in a
signed square root of curvature (denser near straight, as the arcs are), each scenario weighted
alike, half of the primitives from the straight roads' paths and half from the curves'
(``CURVES``); the two primitives that hold a straight path are kept (a vocabulary needs its
"keep lane").
Nothing is rendered: a few minutes on one core.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model_core import ModelConfig
from model_core.decisions import MAX_CURVATURE, PROFILE_MAX_CURVATURE

from .log_format import split_seeds, to_ego
from .sim.env import SCENARIOS, make_env
from .sim.expert import HORIZON_STEPS, install_expert

PROFILE_POINTS = 5
CURVES = ("roundabout", "racetrack")  # the scenarios whose roads curve
MIN_PATH_M = 5.0  # shorter paths (a stop) say nothing of the road's shape


def path_profile(xy: np.ndarray, points: int = PROFILE_POINTS) -> np.ndarray | None:
    """Ego-frame positions (40, 2) after now -> curvature (1/m) at ``points`` fractions of the
    path's length, or None for a path shorter than ``MIN_PATH_M``."""
    pts = np.concatenate([np.zeros((1, 2)), xy])
    step = np.diff(pts, axis=0)
    ds = np.hypot(step[:, 0], step[:, 1])
    total = ds.sum()
    if total < MIN_PATH_M:
        return None
    sigma = (np.cumsum(ds) - ds / 2) / total  # each step's middle
    theta = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    basis = np.stack([sigma, sigma**2, sigma**3], axis=1)
    (a, b, c), *_ = np.linalg.lstsq(basis, theta, rcond=None)
    u = np.linspace(0.0, 1.0, points)
    return np.clip((a + 2 * b * u + 3 * c * u**2) / total, -PROFILE_MAX_CURVATURE, PROFILE_MAX_CURVATURE)


def expert_profiles(scenario: str, seeds: list[int], seconds: float = 20.0) -> np.ndarray:
    """Every step's path profile of the expert driving these seeds: (N, PROFILE_POINTS)."""
    out = []
    for seed in seeds:
        env, _ = make_env(scenario)
        env.reset(seed=seed)
        install_expert(env, SCENARIOS[scenario].get("expert_speed"))
        u = env.unwrapped
        track = []
        for _ in range(round(seconds / 0.1) + HORIZON_STEPS):
            v = u.vehicle
            track.append((v.position.copy(), float(v.heading)))
            _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
            if terminated or truncated or u.vehicle.crashed:
                break
        env.close()
        pos = np.stack([p for p, _ in track])
        for k in range(len(track) - HORIZON_STEPS):
            p = path_profile(to_ego(pos[k + 1 : k + 1 + HORIZON_STEPS], pos[k], track[k][1]))
            if p is not None:
                out.append(p)
    return np.array(out).reshape(-1, PROFILE_POINTS)


def _warp(k: np.ndarray) -> np.ndarray:
    return np.sign(k) * np.sqrt(np.abs(k) / MAX_CURVATURE)


def _unwarp(w: np.ndarray) -> np.ndarray:
    return np.sign(w) * w**2 * MAX_CURVATURE


def cluster(profiles: list[np.ndarray], k: int, seed: int = 0, iters: int = 100) -> np.ndarray:
    """k-means (k-means++ start) of the profiles of each scenario, each scenario's weight alike,
    in ``_warp``'s space; two of the k centres are fixed at straight, slightly to either side (a
    vocabulary's "keep lane"). Returns (k, P) curvature profiles, by mean curvature."""
    x = np.concatenate([_warp(p) for p in profiles])
    w = np.concatenate([np.full(len(p), 1.0 / len(p)) for p in profiles])
    rng = np.random.default_rng(seed)
    fixed = np.stack([np.full(x.shape[1], -1e-3), np.full(x.shape[1], 1e-3)])
    centres = list(fixed)
    while len(centres) < k:  # k-means++: far from the centres so far, in proportion to weight
        d = np.min([((x - c) ** 2).sum(1) for c in centres], axis=0)
        centres.append(x[rng.choice(len(x), p=w * d / (w * d).sum())])
    c = np.stack(centres)
    for _ in range(iters):
        assign = ((x[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        new = c.copy()
        for j in range(len(fixed), k):
            m = assign == j
            if m.any():
                new[j] = (w[m, None] * x[m]).sum(0) / w[m].sum()
        if np.allclose(new, c):
            break
        c = new
    out = _unwarp(c)
    return out[np.argsort(out.mean(1), kind="stable")]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="JSON file of the path profiles")
    ap.add_argument("--episodes", type=int, default=8, help="training seeds per scenario")
    ap.add_argument("--preset", default="tiny", help="the model config whose n_lateral the vocabulary fills")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default=None, help="the expert's path profiles, kept here (.npz) and read back")
    args = ap.parse_args(argv)
    cfg = ModelConfig.from_name(args.preset)
    seeds = split_seeds("train", args.episodes)
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.exists():
        with np.load(cache) as z:
            per = {sc: z[sc] for sc in SCENARIOS}
    else:
        per = {sc: expert_profiles(sc, seeds) for sc in SCENARIOS}
        if cache is not None:
            np.savez(cache, **per)
    for sc, p in per.items():
        print(f"{sc}: {len(p)} paths")
    # the curves' paths vary far more than the straight roads' (rings, S-bends against lane
    # changes), so one clustering would spend nearly every centre on them: each kind of road gets
    # half of the primitives (each clustering keeps its own straight pair; one pair is kept)
    half = cfg.n_lateral // 2 + 1
    straight = cluster([per[sc] for sc in SCENARIOS if sc not in CURVES], half, args.seed)
    curves = cluster([per[sc] for sc in CURVES], cfg.n_lateral - half + 2, args.seed)
    curves = curves[np.abs(curves).max(1) > 1e-5]  # its straight pair: the other one's stands
    profiles = np.concatenate([straight, curves])
    profiles = profiles[np.argsort(profiles.mean(1), kind="stable")]
    Path(args.out).write_text(
        json.dumps(
            {
                "path_profiles": [[round(float(v), 6) for v in row] for row in profiles],
                "points": PROFILE_POINTS,
                "source": {"episodes": args.episodes, "seeds": seeds, "scenarios": list(SCENARIOS)},
            },
            indent=1,
        )
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
