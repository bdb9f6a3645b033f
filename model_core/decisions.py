"""The decision vocabulary D = P x S (paper appendix "Decision token configuration").

N_lat lateral path primitives times N_lon longitudinal speed profiles: 20 x 20 = 400 decisions.
A path primitive is a circular arc of signed curvature (left positive), from keeping straight to a
15 m radius, spaced quadratically so that gentle lane changes and tight roundabout turns both have
primitives near them; a speed profile is a constant acceleration, speed floored at zero. The
coarse trajectory of a decision drives its speed profile along its arc, so the same path
primitive means the same road geometry at any speed (an arc, not an end offset, is what a
curved road needs). Each decision has a meaning and a coarse trajectory, given the current
speed. Labels come from winner-take-all under a scorer (the paper uses EPDMS sub-scores; ``training.scoring`` provides a
NAVSIM-style PDMS), and the top-D candidates restrict sampling.

Index of decision (i_lat, j_lon) = i_lat * N_lon + j_lon. Ego frame: x forward, y left, metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .config import ModelConfig

MAX_CURVATURE = 1.0 / 15.0  # 1/m: a 15 m radius, tighter than a roundabout lane
KEEP_CURVATURE = 1.0 / 1000.0  # 1/m: below this an arc reads as keeping the path
ACCEL_RANGE = (-4.0, 2.0)  # m/s^2


@dataclass(frozen=True)
class DecisionMeaning:
    index: int
    lateral_index: int
    longitudinal_index: int
    curvature_per_m: float
    longitudinal_accel_mps2: float
    lateral: str
    longitudinal: str


class DecisionVocabulary:
    def __init__(self, cfg: ModelConfig) -> None:
        self.n_lat, self.n_lon = cfg.n_lateral, cfg.n_longitudinal
        self.size = cfg.n_decisions
        self.top_d_default = cfg.top_d
        self.dt, self.n_steps = cfg.action_dt, cfg.n_action_tokens
        u = np.linspace(-1.0, 1.0, self.n_lat)
        self.curvatures = MAX_CURVATURE * u * np.abs(u)  # denser near keeping straight
        self.longitudinal_accels = np.linspace(*ACCEL_RANGE, self.n_lon)

    def split(self, index: int) -> tuple[int, int]:
        if not 0 <= index < self.size:
            raise ValueError(f"decision index must lie in [0, {self.size}), got {index}")
        return divmod(index, self.n_lon)

    def index(self, lateral: int, longitudinal: int) -> int:
        """The decision of path primitive ``lateral`` and speed profile ``longitudinal`` (``split``'s inverse)."""
        if not (0 <= lateral < self.n_lat and 0 <= longitudinal < self.n_lon):
            raise ValueError(f"primitive {lateral} or profile {longitudinal} outside {self.n_lat} x {self.n_lon}")
        return lateral * self.n_lon + longitudinal

    def meaning(self, index: int) -> DecisionMeaning:
        i, j = self.split(index)
        k, acc = float(self.curvatures[i]), float(self.longitudinal_accels[j])
        side = "left" if k > 0 else "right"
        # the two primitives nearest straight both keep the path; the side tells them apart
        lateral = f"keep, drifting {side}" if abs(k) < KEEP_CURVATURE else f"{side}, radius {1 / abs(k):.0f} m"
        longitudinal = (
            "hold speed" if abs(acc) < 0.2 else f"{'accelerate' if acc > 0 else 'brake'} {abs(acc):.1f} m/s^2"
        )
        return DecisionMeaning(index, i, j, k, acc, lateral, longitudinal)

    def trajectories(self, speed: float) -> np.ndarray:
        """Coarse trajectories of all decisions for the current speed (m/s): (size, n_steps, 3)."""
        t = self.dt * np.arange(1, self.n_steps + 1)
        v = np.maximum(0.0, speed + self.longitudinal_accels[:, None] * t[None])  # (n_lon, n_steps)
        arc = np.cumsum(v * self.dt, axis=1)[None]  # (1, n_lon, n_steps) distance along the path
        k = self.curvatures[:, None, None]
        half = k * arc / 2  # half the heading change; sinc keeps the straight limit exact
        chord = arc * np.sinc(half / np.pi)
        x, y = chord * np.cos(half), chord * np.sin(half)
        return np.stack([x, y, k * arc], axis=-1).reshape(self.size, self.n_steps, 3)

    def accelerations(self, speed: float) -> np.ndarray:
        """The controls of every decision's coarse trajectory at this speed: (size, n_steps, 2)
        a_x (its speed profile's acceleration while the speed stays above zero) and a_y (speed^2
        times its path's curvature), m/s^2 in the car's own frame, unclipped."""
        t = self.dt * np.arange(self.n_steps)
        v = np.maximum(0.0, speed + self.longitudinal_accels[:, None] * t[None])  # (n_lon, n_steps)
        ax = np.where(v > 0, self.longitudinal_accels[:, None], 0.0)
        ay = self.curvatures[:, None, None] * v[None] ** 2  # (n_lat, n_lon, n_steps)
        return np.stack([np.broadcast_to(ax, ay.shape), ay], axis=-1).reshape(self.size, self.n_steps, 2)

    def label(self, scorer: Callable[[np.ndarray], np.ndarray], speed: float) -> tuple[int, np.ndarray]:
        """Winner-take-all: score every decision's coarse trajectory, return (argmax, scores)."""
        scores = np.asarray(scorer(self.trajectories(speed)), dtype=np.float64)
        if scores.shape != (self.size,):
            raise ValueError(f"scorer must return {self.size} scores, got shape {scores.shape}")
        return int(np.argmax(scores)), scores

    def top_d(self, scores, d: int | None = None) -> np.ndarray:
        """Indices of the d best decisions (by score or probability), best first."""
        d = self.top_d_default if d is None else d
        if not 1 <= d <= self.size:
            raise ValueError(f"top-D must lie in [1, {self.size}], got {d}")
        scores = np.asarray(scores)
        return np.argsort(-scores, kind="stable")[:d]
