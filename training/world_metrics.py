"""What the world model's imagined frames and surprise are worth to a caller, measured by the cars
in them and by what a safety service would threshold.

Cars in a frame (``find_cars``): highway-env draws the other cars in light blue (body (100, 200,
255)): pixels whose blue exceeds their red by ``BLUE_OVER_RED`` or more, in 8-connected components
of at least ``MIN_CAR_PX`` pixels; the ego is green (``sim.env.EGO_COLOUR``: green over red and
blue by ``GREEN_OVER`` or more). Centres are in the ego frame at the frame's own time, metres (x
forward, y left), by the model's camera geometry (``ModelConfig.camera_px_per_m``,
``camera_ego_px``).

Matching (``match_cars``): real and imagined cars one to one (the assignment of least total
distance), a pair counted only within ``MATCH_RADIUS_M``. Per horizon: recall (matched / real),
precision (matched / imagined), the matched pairs' mean centre error in metres, and the ego's
own: the distance of the imagined ego's centre from where the camera puts it (a missing ego
counts as missing). ``frame_metrics`` pools them over scenes; ``training.evaluate`` reports the
model beside two baselines: the last context frame repeated, and the real future through the VQ
tokenizer and back (what the tokens can hold at best).

Surprise (``auroc``): how well a score ranks unsafe counterfactuals above safe ones, 0.5 for
chance, 1 for every unsafe one above every safe one (ties count half; the Mann-Whitney U over
the pairs).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment
from scipy.stats import rankdata

BLUE_OVER_RED = 60  # the other cars' body: blue minus red at least this
GREEN_OVER = 100  # the ego's body: green minus red and minus blue at least this
MIN_CAR_PX = 40  # smaller components are edges and noise (a car is about 20 x 8 px at 4 px/m)
MATCH_RADIUS_M = 3.0


def _centres(mask: np.ndarray, min_px: int) -> np.ndarray:
    """(n, 2) pixel centres (column, row) of the 8-connected components of at least ``min_px``."""
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
    if n == 0:
        return np.zeros((0, 2))
    sizes = ndimage.sum_labels(mask, labels, range(1, n + 1))
    keep = [k + 1 for k in range(n) if sizes[k] >= min_px]
    if not keep:
        return np.zeros((0, 2))
    rows_cols = np.array(ndimage.center_of_mass(mask, labels, keep), dtype=np.float64)
    return rows_cols[:, ::-1]


def to_ego_m(px: np.ndarray, cfg) -> np.ndarray:
    """Pixel centres (column, row) -> ego-frame metres (x forward, y left)."""
    col0, row0 = cfg.camera_ego_px
    return np.stack([(px[:, 0] - col0), (row0 - px[:, 1])], axis=1) / cfg.camera_px_per_m


def find_cars(frame: np.ndarray, cfg) -> np.ndarray:
    """The other cars' centres in an RGB frame (H, W, 3) uint8: (n, 2) ego-frame metres."""
    f = frame.astype(np.int16)
    mask = (f[..., 2] - f[..., 0] >= BLUE_OVER_RED) & (f[..., 2] >= 40)
    return to_ego_m(_centres(mask, MIN_CAR_PX), cfg)


def find_ego(frame: np.ndarray, cfg) -> np.ndarray | None:
    """The ego's centre (2,) in ego-frame metres, or None where no ego is drawn."""
    f = frame.astype(np.int16)
    mask = (f[..., 1] - f[..., 0] >= GREEN_OVER) & (f[..., 1] - f[..., 2] >= GREEN_OVER)
    c = _centres(mask, MIN_CAR_PX)
    if not len(c):
        return None
    near = np.argmin(np.hypot(c[:, 0] - cfg.camera_ego_px[0], c[:, 1] - cfg.camera_ego_px[1]))
    return to_ego_m(c[near : near + 1], cfg)[0]


def match_cars(real: np.ndarray, imagined: np.ndarray, radius: float = MATCH_RADIUS_M) -> np.ndarray:
    """Distances (m) of the one-to-one matched pairs within ``radius``, the assignment of least
    total distance."""
    if not len(real) or not len(imagined):
        return np.zeros(0)
    d = np.linalg.norm(real[:, None] - imagined[None], axis=-1)
    cost = np.where(d <= radius, d, 1e6)
    r, c = linear_sum_assignment(cost)
    keep = d[r, c] <= radius
    return d[r, c][keep]


def frame_metrics(pairs: list[tuple[np.ndarray, np.ndarray]], cfg) -> dict:
    """Pooled over (real frame, imagined frame) pairs of one horizon: recall, precision, the
    matched pairs' mean centre error (m), the imagined ego's mean error (m) and the share of
    frames where it is missing."""
    n_real = n_imag = 0
    errors: list[float] = []
    ego_err: list[float] = []
    ego_missing = 0
    for real, imagined in pairs:
        a, b = find_cars(real, cfg), find_cars(imagined, cfg)
        n_real, n_imag = n_real + len(a), n_imag + len(b)
        errors += list(match_cars(a, b))
        ego = find_ego(imagined, cfg)
        if ego is None:
            ego_missing += 1
        else:
            ego_err.append(float(np.hypot(*ego)))
    matched = len(errors)
    return {
        "frames": len(pairs),
        "real_cars": n_real,
        "recall": matched / n_real if n_real else None,
        "precision": matched / n_imag if n_imag else None,
        "centre_error_m": float(np.mean(errors)) if errors else None,
        "ego_error_m": float(np.mean(ego_err)) if ego_err else None,
        "ego_missing": ego_missing / len(pairs) if pairs else None,
    }


def auroc(scores, unsafe) -> float | None:
    """P(score of an unsafe item > score of a safe one), ties half; None without both kinds."""
    s, u = np.asarray(scores, dtype=np.float64), np.asarray(unsafe, dtype=bool)
    n_pos, n_neg = int(u.sum()), int((~u).sum())
    if not n_pos or not n_neg:
        return None
    # the U statistic from the ranks (ties get their mean rank, so count half): n log n, where the
    # pairs themselves would take n_pos x n_neg memory
    greater = rankdata(s)[u].sum() - n_pos * (n_pos + 1) / 2
    return float(greater / (n_pos * n_neg))
