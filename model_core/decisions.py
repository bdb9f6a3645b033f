"""The decision vocabulary D = P x S (paper appendix "Decision token configuration").

N_lat lateral path primitives (a smooth lateral displacement reached at the horizon) times
N_lon longitudinal speed profiles (a constant acceleration, speed floored at zero): 20 x 20 = 400
decisions. Each has a meaning and a coarse trajectory, given the current speed. Labels come from
winner-take-all under a scorer (the paper uses EPDMS sub-scores; ``training.scoring`` provides a
NAVSIM-style PDMS), and the top-D candidates restrict sampling.

Index of decision (i_lat, j_lon) = i_lat * N_lon + j_lon. Ego frame: x forward, y left, metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .action_tokens import quintic_blend
from .config import ModelConfig

MAX_LATERAL_M = 9.5  # two 4 m lanes and a margin
ACCEL_RANGE = (-4.0, 2.0)  # m/s^2
LATERAL_FULL_DISTANCE_M = 20.0  # below this distance travelled, lateral moves shrink in proportion


@dataclass(frozen=True)
class DecisionMeaning:
    index: int
    lateral_index: int
    longitudinal_index: int
    lateral_offset_m: float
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
        self.lateral_offsets = MAX_LATERAL_M * u * np.abs(u)  # denser near keeping the path
        self.longitudinal_accels = np.linspace(*ACCEL_RANGE, self.n_lon)

    def split(self, index: int) -> tuple[int, int]:
        if not 0 <= index < self.size:
            raise ValueError(f"decision index must lie in [0, {self.size}), got {index}")
        return divmod(index, self.n_lon)

    def meaning(self, index: int) -> DecisionMeaning:
        i, j = self.split(index)
        off, acc = float(self.lateral_offsets[i]), float(self.longitudinal_accels[j])
        lateral = "keep" if abs(off) < 0.5 else f"{'left' if off > 0 else 'right'} {abs(off):.1f} m"
        longitudinal = (
            "hold speed" if abs(acc) < 0.2 else f"{'accelerate' if acc > 0 else 'brake'} {abs(acc):.1f} m/s^2"
        )
        return DecisionMeaning(index, i, j, off, acc, lateral, longitudinal)

    def trajectories(self, speed: float) -> np.ndarray:
        """Coarse trajectories of all decisions for the current speed (m/s): (size, n_steps, 3)."""
        t = self.dt * np.arange(1, self.n_steps + 1)
        v = np.maximum(0.0, speed + self.longitudinal_accels[:, None] * t[None])  # (n_lon, n_steps)
        x = np.cumsum(v * self.dt, axis=1)
        scale = np.minimum(1.0, x[:, -1:] / LATERAL_FULL_DISTANCE_M)  # (n_lon, 1)
        y = self.lateral_offsets[:, None, None] * scale[None] * quintic_blend(t / t[-1])[None, None]
        xx = np.broadcast_to(x[None], y.shape)
        dx = np.diff(np.concatenate([np.zeros(xx.shape[:2] + (1,)), xx], axis=-1), axis=-1)
        dy = np.diff(np.concatenate([np.zeros(y.shape[:2] + (1,)), y], axis=-1), axis=-1)
        heading = np.arctan2(dy, np.maximum(dx, 1e-6))
        return np.stack([xx, y, heading], axis=-1).reshape(self.size, self.n_steps, 3)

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
