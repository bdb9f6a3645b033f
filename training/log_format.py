"""The on-disk format of driving logs, and scenes cut from them.

One compressed ``.npz`` per episode, ``<root>/<split>/<scenario>-<seed:05d>.npz``, holding:

- ``meta``       JSON string: scenario, seed, split, dt (0.1 s), frame_every (5 steps = 2 Hz),
                 raster geometry, camera geometry, highway-env config; how the expert was
                 driven: ``perturbed`` and ``push_scale`` (``collect --perturb``),
                 ``lead_brakes`` ([step, m/s^2] of each brake forced on the car ahead,
                 ``--lead-brake``), ``headway_s`` (its IDM time gap), ``headway_drawn`` (that gap
                 drawn by ``--headway``; absent in older logs) and ``drawn_speed``
                 (``--speed-range``; null where the scenario's own).
- ``ego``        (T, 6) float64 per 0.1 s step: world x, y, heading (rad, highway-env's screen
                 convention: y down, heading clockwise), vx, vy (world m/s), speed (m/s).
- ``agents``     (T, K, 6) float32: other vehicles within 150 m: world x, y, heading, speed,
                 length, width; NaN rows are padding.
- ``crashed``    (T,) bool: the ego is in a collision at that step.
- ``perturbed``  (T,) bool: the expert's controls were pushed off at that step (``collect
                 --perturb``; absent in logs without pushes, read as all False).
- ``frame_steps``(F,) int: the steps at which camera frames were rendered (every 5th).
- ``frames``     (F, H, W, 3) uint8: bird's-eye camera, rotated so the ego drives to the right,
                 the ego at ``camera_ego_px``, ``camera_px_per_m`` pixels per metre.
- ``drivable``   (F, ceil(NX*NY/8)) uint8: bit-packed drivable-area raster in the ego frame of
                 each frame step (x forward, y left), cells of ``raster_res`` m from
                 (``raster_x0``, ``raster_y0``), NX x NY cells, row-major over (x, y).

Frames of reference for training: the ego frame at the scene's time, x forward, y left; the
world frame is converted with ``to_ego`` (y flipped: highway-env's y points to the right of a
car driving along +x).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_core.calls import ego_range

DT = 0.1
FRAME_EVERY = 5
RASTER = {"raster_x0": -40.0, "raster_y0": -60.0, "raster_res": 0.5, "raster_nx": 360, "raster_ny": 240}
SPLITS = ("train", "val", "test")


def split_of(seed: int) -> str:
    """Episodes are split by seed: 0 mod 10 -> test, 1 mod 10 -> val, others -> train."""
    return {0: "test", 1: "val"}.get(seed % 10, "train")


def split_seeds(split: str, n: int, first: int = 0) -> list[int]:
    """The first n episode seeds of a split from ``first`` on (``split_of``): the closed loop's
    val and test episodes, and the training seeds that the data commands drive."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    out, seed = [], first
    while len(out) < n:
        if split_of(seed) == split:
            out.append(seed)
        seed += 1
    return out


def to_ego(xy: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """World positions (..., 2) -> ego frame (x forward, y left) of a car at ego_xy, ego_heading."""
    d = np.asarray(xy, dtype=np.float64) - ego_xy
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    forward = c * d[..., 0] + s * d[..., 1]
    right = -s * d[..., 0] + c * d[..., 1]
    return np.stack([forward, -right], axis=-1)


def from_ego(xy: np.ndarray, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """Ego-frame positions (..., 2) (x forward, y left) of a car at ego_xy, ego_heading -> world:
    the inverse of ``to_ego``."""
    xy = np.asarray(xy, dtype=np.float64)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    return np.stack([ego_xy[0] + c * xy[..., 0] + s * xy[..., 1], ego_xy[1] + s * xy[..., 0] - c * xy[..., 1]], axis=-1)


def ego_motion(xy: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Velocity, acceleration (ego frame now, m/s and m/s^2) and yaw rate (rad/s, left positive)
    from the last three world positions (3, 2) and the last two headings (2,), oldest first,
    0.1 s apart. The velocity is the motion over the last step, not speed times heading:
    highway-env's bicycle moves along its heading plus a slip angle, so in a curve the two differ
    by up to 0.2 rad, and a trajectory starting from the wrong velocity would need a jump in
    lateral acceleration (beyond the action grid) at its first step. That slip follows the steering
    at once, so where the wheel turns the second difference jumps (lateral "accelerations" of up
    to 55 m/s^2 in the expert's lane changes, in 0.5-2% of steps): the estimate is clipped to the
    ego state's documented ranges (``model_core.calls.ego_range``), in the logs, the closed loop
    and ``dwam drive`` alike, so the model is served what it was trained on and no request of
    the project's own clients is refused."""
    prev, before = to_ego(xy[1], xy[2], heading[1]), to_ego(xy[0], xy[2], heading[1])
    velocity = -prev / DT
    acceleration = (velocity - (prev - before) / DT) / DT
    return ego_range(velocity, acceleration, float(-_wrap(heading[1] - heading[0]) / DT))


def ego_heading(world_heading, ego_world_heading: float):
    """World headings -> ego-frame headings (counter-clockwise positive, y left)."""
    return -_wrap(np.asarray(world_heading) - ego_world_heading)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class Episode:
    path: Path
    meta: dict
    ego: np.ndarray
    agents: np.ndarray
    crashed: np.ndarray
    perturbed: np.ndarray
    frame_steps: np.ndarray
    frames: np.ndarray
    drivable: np.ndarray

    @classmethod
    def load(cls, path: str | Path) -> Episode:
        with np.load(path, allow_pickle=False) as z:
            return cls(
                Path(path),
                json.loads(str(z["meta"])),
                z["ego"],
                z["agents"],
                z["crashed"],
                z["perturbed"] if "perturbed" in z else np.zeros(len(z["crashed"]), dtype=bool),
                z["frame_steps"],
                z["frames"],
                z["drivable"],
            )

    def raster(self, f: int) -> np.ndarray:
        """(NX, NY) bool drivable area in the ego frame of frame f."""
        nx, ny = self.meta["raster_nx"], self.meta["raster_ny"]
        return np.unpackbits(self.drivable[f])[: nx * ny].reshape(nx, ny).astype(bool)


@dataclass
class SceneRecord:
    """A scene at frame f of an episode, everything in the ego frame at that time."""

    episode: str
    frame: int
    step: int
    context_frames: list[int]  # frame indices, oldest first, the current last
    future_frames: list[int]
    velocity: np.ndarray  # (2,) vx, vy m/s
    acceleration: np.ndarray  # (2,)
    yaw_rate: float
    command: str
    future: np.ndarray  # (40, 3) x, y, heading at t + 0.1 .. 4.0 s
    agents: np.ndarray  # (41, K, 5) x, y, heading, length, width at t .. t + 4.0 s (NaN padding)
    agent_speeds: np.ndarray  # (41, K)
    raster: np.ndarray  # (NX, NY) bool
    raster_geometry: dict
    crashed_ahead: bool  # the log itself crashes within the horizon


def scene_at(
    ep: Episode, f: int, n_context: int = 3, future_every: int = 2, n_future: int = 4, horizon_steps: int = 40
) -> SceneRecord | None:
    """Cut the scene at frame f, or None where history or future run off the episode."""
    step = int(ep.frame_steps[f])
    ctx = [f - k for k in range(n_context - 1, -1, -1)]
    fut = [f + future_every * (k + 1) for k in range(n_future)]
    if ctx[0] < 0 or fut[-1] >= len(ep.frame_steps) or step + horizon_steps >= len(ep.ego) or step < 2:
        return None
    if ep.perturbed[step : step + horizon_steps].any():  # the future would hold a push, not the expert
        return None
    e = ep.ego
    pos, th = e[step, :2], e[step, 2]
    fut_pos = to_ego(e[step + 1 : step + 1 + horizon_steps, :2], pos, th)
    fut_head = ego_heading(e[step + 1 : step + 1 + horizon_steps, 2], th)
    velocity, acceleration, yaw_rate = ego_motion(e[step - 2 : step + 1, :2], e[step - 1 : step + 1, 2])
    turn = float(fut_head[-1])
    command = "left" if turn > 0.35 else "right" if turn < -0.35 else "straight"
    ag = ep.agents[step : step + horizon_steps + 1]
    agents = np.full(ag.shape[:2] + (5,), np.nan)
    agents[..., :2] = to_ego(ag[..., :2], pos, th)
    agents[..., 2] = ego_heading(ag[..., 2], th)
    agents[..., 3:5] = ag[..., 4:6]
    geometry = {k: ep.meta[k] for k in RASTER}
    return SceneRecord(
        episode=ep.path.stem,
        frame=f,
        step=step,
        context_frames=ctx,
        future_frames=fut,
        velocity=velocity,
        acceleration=acceleration,
        yaw_rate=yaw_rate,
        command=command,
        future=np.concatenate([fut_pos, fut_head[:, None]], axis=1),
        agents=agents,
        agent_speeds=ag[..., 3],
        raster=ep.raster(f),
        raster_geometry=geometry,
        crashed_ahead=bool(ep.crashed[step : step + horizon_steps + 1].any()),
    )


def episodes(root: str | Path, split: str) -> list[Path]:
    return sorted((Path(root) / split).glob("*.npz"))
