"""NAVSIM-style non-reactive scoring of 4 s trajectories against a logged scene.

Sub-scores, each in {0, 1} except EP (NAVSIM v1, Dauner et al. 2024):
- NC  no at-fault collision: the ego box never overlaps another vehicle's logged box at the same
      time; a vehicle whose centre is behind the ego (it drove into us) is not the ego's fault.
- DAC drivable-area compliance: every corner of the ego box stays on the logged drivable raster
      (grown by 0.5 m, see ``ScoringScene.from_record``).
- TTC time to collision: keeping its speed and heading for up to 1 s from any pose, the ego
      would not hit a vehicle ahead of it.
- EP  ego progress: progress along the log's own path over the log's progress, clipped to [0, 1]
      (1 when the log moves less than 5 m).
- C   comfort, NAVSIM's bounds: longitudinal acceleration in [-4.05, 2.40] m/s^2, |lateral
      acceleration| <= 4.89, |jerk| <= 8.37 m/s^3, |longitudinal jerk| <= 4.13, |yaw rate| <= 0.95
      rad/s, |yaw acceleration| <= 1.93 rad/s^2 (derivatives of the current state and the plan from a
      Savitzky-Golay fit over 15 samples, as NAVSIM).
PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12.

Everything is vectorised over trajectories so that all 400 decisions of a scene score at once.
Frames: the scene's ego frame, x forward, y left, metres, 10 Hz poses at 0.1 .. 4.0 s.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation
from scipy.signal import savgol_filter

from model_core.geometry import (
    COLLISION_MARGIN_M,
    DT,
    EGO_LENGTH,
    EGO_WIDTH,
    PDMS_WEIGHTS,
    ROAD_MARGIN_M,
    TTC_HORIZONS_S,
)

MIN_PROGRESS_M = 5.0
DAC_TOLERANCE_M = 0.5
COMFORT = {
    "min_lon_accel": -4.05,
    "max_lon_accel": 2.40,
    "max_lat_accel": 4.89,
    "max_jerk": 8.37,
    "max_lon_jerk": 4.13,
    "max_yaw_rate": 0.95,
    "max_yaw_accel": 1.93,
}


@dataclass
class ScoringScene:
    agents: np.ndarray  # (41, K, 5) x, y, heading, length, width at t = 0 .. 4.0 s; NaN padding
    raster: np.ndarray  # (NX, NY) bool drivable area
    raster_x0: float
    raster_y0: float
    raster_res: float
    reference: np.ndarray  # (40, 3) the log's own trajectory
    velocity: np.ndarray  # (2,) current velocity

    @classmethod
    def from_record(cls, rec) -> ScoringScene:
        """From a logged scene (``logs.SceneRecord``)."""
        return cls.from_arrays(rec.agents, rec.raster, rec.raster_geometry, rec.future, rec.velocity)

    @classmethod
    def from_arrays(cls, agents, raster, geometry: dict, reference, velocity) -> ScoringScene:
        """From the scene's arrays and its raster's geometry (``logs.RASTER``'s keys); the raster is
        grown by DAC_TOLERANCE_M, which closes the slivers between joined lane polygons (roundabout
        entries) that the log's own car cuts across."""
        grow = max(0, round(DAC_TOLERANCE_M / geometry["raster_res"]))
        raster = binary_dilation(raster, iterations=grow) if grow else raster
        g = geometry
        return cls(agents, raster, g["raster_x0"], g["raster_y0"], g["raster_res"], reference, velocity)


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """(...,) box parameters -> (..., 4, 2) corners."""
    c, s = np.cos(heading), np.sin(heading)
    dx = np.array([1, 1, -1, -1]) * 0.5
    dy = np.array([1, -1, -1, 1]) * 0.5
    lx = np.asarray(length)[..., None] * dx
    ly = np.asarray(width)[..., None] * dy
    cx = np.asarray(x)[..., None] + c[..., None] * lx - s[..., None] * ly
    cy = np.asarray(y)[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([cx, cy], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for rectangles given as corners (..., 4, 2), broadcasting."""
    result = None
    for box in (a, b):
        for e in range(2):
            edge = box[..., e + 1, :] - box[..., e, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)[..., None, :]  # (..., 1, 2)
            pa = (a * axis).sum(-1)
            pb = (b * axis).sum(-1)
            sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
            result = sep if result is None else result | sep
    return ~result


def _velocities(poses: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """(N, T, 3) poses -> (N, T, 2) velocities by backward differences from the origin."""
    xy = np.concatenate([np.zeros((poses.shape[0], 1, 2)), poses[..., :2]], axis=1)
    return np.diff(xy, axis=1) / DT


def _contacts(
    poses: np.ndarray, agents: np.ndarray, t_agent: np.ndarray, margin: tuple[float, float] = (0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Ego boxes at poses (N, T), grown by ``margin`` (m ahead and behind, m to either side),
    against agents at times t_agent (T,): overlap (N, T, K) and whether each agent's centre is
    ahead of the ego in the ego's own frame at that pose."""
    length, width = EGO_LENGTH + 2 * margin[0], EGO_WIDTH + 2 * margin[1]
    N, T = poses.shape[:2]
    ag = agents[t_agent]  # (T, K, 5)
    valid = ~np.isnan(ag[..., 0])  # (T, K)
    agf = np.nan_to_num(ag)
    hit = np.zeros((N, T, ag.shape[1]), dtype=bool)
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    dx = agf[None, ..., 0] - poses[..., None, 0]
    dy = agf[None, ..., 1] - poses[..., None, 1]
    ahead = dx * c[..., None] + dy * s[..., None] > 0
    near = valid[None] & (np.hypot(dx, dy) < 0.5 * (length + agf[None, ..., 3]) + 1.0)
    if near.any():
        ego_c = box_corners(poses[..., 0], poses[..., 1], poses[..., 2], length, width)  # (N, T, 4, 2)
        ag_c = box_corners(agf[..., 0], agf[..., 1], agf[..., 2], agf[..., 3], agf[..., 4])  # (T, K, 4, 2)
        n, t, k = np.nonzero(near)
        hit[n, t, k] = boxes_overlap(ego_c[n, t], ag_c[t, k])
    return hit, ahead


def no_collision(
    poses: np.ndarray, scene: ScoringScene, margin: tuple[float, float] = (0.0, 0.0), at_fault: bool = True
) -> np.ndarray:
    """At fault: at the first moment of contact with a vehicle, that vehicle was ahead of the ego
    (the ego box grown by ``margin``, m ahead and behind, m to either side); without
    ``at_fault``, any contact."""
    T = poses.shape[1]
    hit, ahead = _contacts(poses, scene.agents, np.arange(1, T + 1), margin)
    if not at_fault:
        return ~hit.any(axis=(1, 2))
    first = hit.argmax(axis=1)  # (N, K) first contact time (0 where none)
    ahead_at_first = np.take_along_axis(ahead, first[:, None, :], axis=1)[:, 0]
    return ~(hit.any(axis=1) & ahead_at_first).any(-1)


def time_to_collision(poses: np.ndarray, scene: ScoringScene) -> np.ndarray:
    N, T = poses.shape[:2]
    vel = _velocities(poses, scene.velocity)
    bad = np.zeros(N, dtype=bool)
    last = scene.agents.shape[0] - 1
    for h in TTC_HORIZONS_S:
        projected = poses.copy()
        projected[..., :2] = poses[..., :2] + vel * h
        t_agent = np.minimum(np.arange(1, T + 1) + round(h / DT), last)
        hit, ahead = _contacts(projected, scene.agents, t_agent)
        bad |= (hit & ahead).any(axis=(1, 2))
    return ~bad


def drivable_area(poses: np.ndarray, scene: ScoringScene) -> np.ndarray:
    corners = box_corners(poses[..., 0], poses[..., 1], poses[..., 2], EGO_LENGTH, EGO_WIDTH)  # (N, T, 4, 2)
    return _on_raster(corners, scene).all(axis=(1, 2))


def arc_length(path: np.ndarray) -> np.ndarray:
    """Distance along a path of ego-frame positions (N, 2+) from the origin: (N + 1,), 0 first."""
    xy = np.concatenate([np.zeros((1, 2)), path[:, :2]])
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])


def ego_progress(poses: np.ndarray, scene: ScoringScene) -> np.ndarray:
    ref = np.concatenate([np.zeros((1, 2)), scene.reference[:, :2]])
    s = arc_length(scene.reference)
    total = s[-1]
    if total < MIN_PROGRESS_M:
        return np.ones(poses.shape[0])
    # extend the reference along its last direction so that longer plans project beyond its end
    seg = ref[1:] - ref[:-1]
    end_dir = seg[-1] / max(np.hypot(*seg[-1]), 1e-6)
    ref = np.concatenate([ref, ref[-1:] + 200.0 * end_dir])
    s = np.concatenate([s, [s[-1] + 200.0]])
    a, b = ref[:-1], ref[1:]
    ab = b - a
    p = poses[:, -1, :2][:, None, :]  # (N, 1, 2)
    u = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-9), 0, 1)  # (N, S)
    closest = a + u[..., None] * ab
    dist = np.hypot(*(p - closest).transpose(2, 0, 1))
    j = dist.argmin(-1)
    prog = s[j] + u[np.arange(len(j)), j] * np.hypot(*ab[j].T)
    return np.clip(prog / total, 0.0, 1.0)


@functools.lru_cache(maxsize=32)
def _savgol_matrix(n: int, win: int, order: int, deriv: int) -> np.ndarray:
    """``savgol_filter`` over n samples 0.1 s apart (its default edge fit) as the linear map it
    is: (n, n), made once per shape."""
    return savgol_filter(np.eye(n), win, order, deriv=deriv, delta=DT, axis=0)


def _savgol(x: np.ndarray, win: int, order: int, deriv: int) -> np.ndarray:
    """``savgol_filter(x, win, order, deriv, delta=DT, axis=1)`` for x (N, n, ...)."""
    return np.einsum("ij,nj...->ni...", _savgol_matrix(x.shape[1], win, order, deriv), x)


def comfort(poses: np.ndarray, scene: ScoringScene) -> np.ndarray:
    N, T = poses.shape[:2]
    xy = np.concatenate([np.zeros((N, 1, 2)), poses[..., :2]], axis=1)  # the current state, then the plan
    heading = np.concatenate([np.zeros((N, 1)), poses[..., 2]], axis=1)
    win = min(15, T + 1 - (T % 2))  # NAVSIM's Savitzky-Golay window
    vel = _savgol(xy, win, 2, 1)
    acc = _savgol(xy, win, 2, 2)
    jerk = _savgol(xy, win, 3, 3)
    yaw_rate = _savgol(np.unwrap(heading, axis=1), win, 2, 1)
    yaw_acc = _savgol(np.unwrap(heading, axis=1), win, 2, 2)
    speed = np.hypot(vel[..., 0], vel[..., 1])
    direction = np.where(
        speed[..., None] > 0.2,
        vel / np.maximum(speed[..., None], 1e-6),
        np.stack([np.cos(heading), np.sin(heading)], -1),
    )
    lon_acc = (acc * direction).sum(-1)
    lat_acc = acc[..., 1] * direction[..., 0] - acc[..., 0] * direction[..., 1]
    lon_jerk = (jerk * direction).sum(-1)
    b = COMFORT
    ok = (
        (lon_acc >= b["min_lon_accel"])
        & (lon_acc <= b["max_lon_accel"])
        & (np.abs(lat_acc) <= b["max_lat_accel"])
        & (np.hypot(jerk[..., 0], jerk[..., 1]) <= b["max_jerk"])
        & (np.abs(lon_jerk) <= b["max_lon_jerk"])
        & (np.abs(yaw_rate) <= b["max_yaw_rate"])
        & (np.abs(yaw_acc) <= b["max_yaw_accel"])
    )
    return ok.all(-1)


def _on_raster(xy: np.ndarray, scene: ScoringScene) -> np.ndarray:
    """(..., 2) ego-frame points -> (...,) whether each lies on the scene's drivable raster."""
    ix = np.floor((xy[..., 0] - scene.raster_x0) / scene.raster_res).astype(int)
    iy = np.floor((xy[..., 1] - scene.raster_y0) / scene.raster_res).astype(int)
    nx, ny = scene.raster.shape
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    on = np.zeros(xy.shape[:-1], dtype=bool)
    on[inside] = scene.raster[ix[inside], iy[inside]]
    return on


# The ranking of candidates for a policy that replans every 0.5 s (the oracle's): what the closed
# loop punishes, graded where PDMS is all-or-nothing; its margins: ``model_core.geometry``.


def time_on_road(poses: np.ndarray, scene: ScoringScene) -> np.ndarray:
    """(N,) the share of the 4 s before the car first leaves the road, squared: 1 for a plan that
    stays on it, 0.56 for one that leaves at 3 s, 0.06 at 1 s. On the road: the car's centre and
    the points ``ROAD_MARGIN_M`` to either side (the closed loop's rule is the centre on a lane;
    the raster is grown by ``DAC_TOLERANCE_M``). Graded so that, where no candidate stays on the
    road for 4 s (a roundabout's entry, a track's changing curve), the one that stays longest
    wins, and the next replan finds the way on."""
    h = poses[..., 2]
    side = ROAD_MARGIN_M * np.stack([-np.sin(h), np.cos(h)], axis=-1)  # (N, T, 2) to the left
    on = _on_raster(poses[..., :2], scene) & _on_raster(poses[..., :2] + side, scene)
    on &= _on_raster(poses[..., :2] - side, scene)
    T = poses.shape[1]
    first_off = np.where(on.all(1), T, np.argmin(on, axis=1))  # poses before the first one off
    return (first_off / T) ** 2


def rank(trajectories: np.ndarray, scene: ScoringScene) -> np.ndarray:
    """(N, 40, 3) -> (N,) the ranking score: no contact of any kind within a margin x time on the
    road x the weighted sum of PDMS (EP, TTC, comfort). In [0, 1]."""
    poses = np.asarray(trajectories, dtype=np.float64)
    # a grazing pass collides, and so does a car that drives into the ego's side at a junction (the
    # closed loop counts every collision; the other cars here do not react to the candidate)
    nc = no_collision(poses, scene, COLLISION_MARGIN_M, at_fault=False).astype(float)
    ttc, ep, c = time_to_collision(poses, scene), ego_progress(poses, scene), comfort(poses, scene)
    return nc * time_on_road(poses, scene) * pdms(1.0, 1.0, ttc.astype(float), ep, c.astype(float))


def score(trajectories: np.ndarray, scene: ScoringScene) -> dict[str, np.ndarray]:
    """(N, 40, 3) or (40, 3) trajectories -> {"nc", "dac", "ttc", "ep", "c", "pdms"} arrays (N,)."""
    poses = np.asarray(trajectories, dtype=np.float64)
    if poses.ndim == 2:
        poses = poses[None]
    nc = no_collision(poses, scene).astype(float)
    dac = drivable_area(poses, scene).astype(float)
    ttc = time_to_collision(poses, scene).astype(float)
    ep = ego_progress(poses, scene)
    c = comfort(poses, scene).astype(float)
    return {"nc": nc, "dac": dac, "ttc": ttc, "ep": ep, "c": c, "pdms": pdms(nc, dac, ttc, ep, c)}


def pdms(nc, dac, ttc, ep, c):
    """PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12 of the sub-scores (arrays alike)."""
    w = PDMS_WEIGHTS
    return nc * dac * (w["ep"] * ep + w["ttc"] * ttc + w["c"] * c) / sum(w.values())


def reference_distance(trajectories: np.ndarray, scene: ScoringScene) -> np.ndarray:
    """(N, 40, 3) -> (N,) the mean distance (m) of each trajectory from the log's own path."""
    return np.linalg.norm(trajectories[..., :2] - scene.reference[None, :, :2], axis=-1).mean(-1)


def label_decision(
    vocab, scene: ScoringScene, speed: float, candidates: int | None = None, by: str = "pdms"
) -> tuple[int, np.ndarray]:
    """Winner-take-all decision label (paper appendix): the best PDMS (``by="rank"``: the best
    ``rank``) among the vocabulary's coarse trajectories; ties (common: many decisions score 1)
    go to the one closest to the log. ``candidates`` limits the scoring to that many decisions
    nearest the log (mean L2), a 6x cheaper approximation for labelling large datasets; the others
    get -1 in the result."""
    if by not in ("pdms", "rank"):
        raise ValueError(f"by must be 'pdms' or 'rank', got {by!r}")
    trajs = vocab.trajectories(speed)
    l2 = reference_distance(trajs, scene)
    pool = np.arange(len(trajs)) if candidates is None else np.argsort(l2, kind="stable")[:candidates]
    pdms = np.full(len(trajs), -1.0)
    pdms[pool] = score(trajs[pool], scene)["pdms"] if by == "pdms" else rank(trajs[pool], scene)
    best = np.flatnonzero(pdms >= pdms.max() - 1e-9)
    return int(best[np.argmin(l2[best])]), pdms
