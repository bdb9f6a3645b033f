"""The decision vocabulary D = P x S (paper appendix "Decision token configuration").

N_lat lateral path primitives times N_lon longitudinal speed profiles: 20 x 20 = 400 decisions.
A path primitive is a circular arc of signed curvature (left positive), from keeping straight to
the path set's tightest radius (``ModelConfig.decision_paths``, ``config.PATH_SETS``: 15 m or 8 m),
spaced quadratically so that gentle lane changes and tight roundabout turns both have
primitives near them; a speed profile is a constant acceleration, speed floored at zero. The
coarse trajectory of a decision drives its speed profile along its arc, so the same path
primitive means the same road geometry at any speed (an arc, not an end offset, is what a
curved road needs). Each decision has a meaning and a coarse trajectory, given the current
speed. Labels come from winner-take-all under a scorer (the paper uses EPDMS sub-scores; ``training.scoring`` provides a
NAVSIM-style PDMS), and the top-D candidates restrict sampling.

A vocabulary may instead be given its path primitives as curvature profiles (``path_profiles``):
each primitive's curvature at evenly spaced fractions of the path's 4 s length, from now to its
end, linear in between (for example clustered from the logs' own paths, ``training.vocabulary``):
a ring's entry, its arc and its exit, a lane change that settles onto the next lane. The arcs are
the profiles that hold one curvature.

Index of decision (i_lat, j_lon) = i_lat * N_lon + j_lon. Ego frame: x forward, y left, metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .config import PATH_SETS, ModelConfig

MAX_CURVATURE = PATH_SETS["arcs-15m"]  # 1/m: a 15 m radius, tighter than a roundabout lane
# a profile's tightest: the racetrack's 15 m curves, and the way back from outside them
PROFILE_MAX_CURVATURE = 1.0 / 8.0
KEEP_CURVATURE = 1.0 / 1000.0  # 1/m: below this an arc reads as keeping the path
ACCEL_RANGE = (-4.0, 2.0)  # m/s^2


def arc_profiles(n_lat: int, max_curvature: float) -> np.ndarray:
    """Circular arcs as path profiles (n_lat, 1): curvatures from ``-max_curvature`` to
    ``max_curvature``, spaced quadratically (denser near keeping straight)."""
    u = np.linspace(-1.0, 1.0, n_lat)
    return (max_curvature * u * np.abs(u))[:, None]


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
    def __init__(self, cfg: ModelConfig, path_profiles=None) -> None:
        """``path_profiles`` (n_lateral, P >= 2), 1/m: the path primitives' curvature profiles (see
        the module's docstring), or the name of a set of arcs (``PATH_SETS``); None: the config's
        (``ModelConfig.decision_paths``)."""
        self.n_lat, self.n_lon = cfg.n_lateral, cfg.n_longitudinal
        self.size = cfg.n_decisions
        self.top_d_default = cfg.top_d
        self.dt, self.n_steps = cfg.action_dt, cfg.n_action_tokens
        if path_profiles is None:
            path_profiles = cfg.decision_paths
        if isinstance(path_profiles, str):
            if path_profiles not in PATH_SETS:
                raise ValueError(f"unknown path set {path_profiles!r}; known: {sorted(PATH_SETS)}")
            self.profiles = arc_profiles(self.n_lat, PATH_SETS[path_profiles])
            self.curvatures = self.profiles[:, 0]
        else:
            self.profiles = np.asarray(path_profiles, dtype=np.float64)
            if self.profiles.ndim != 2 or self.profiles.shape[0] != self.n_lat or self.profiles.shape[1] < 2:
                raise ValueError(f"path_profiles must have shape ({self.n_lat}, P >= 2), got {self.profiles.shape}")
            if not np.isfinite(self.profiles).all() or np.abs(self.profiles).max() > PROFILE_MAX_CURVATURE:
                raise ValueError(f"path_profiles' curvatures must be finite and within +-{PROFILE_MAX_CURVATURE} 1/m")
            self.curvatures = self.profiles.mean(1)  # each primitive's mean curvature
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
        lateral = _path_text(k)
        if self.profiles.shape[1] > 1:  # a profile: from its curvature now to its curvature at the end
            lateral = f"{_path_text(self.profiles[i, 0])} to {_path_text(self.profiles[i, -1])}"
        longitudinal = (
            "hold speed" if abs(acc) < 0.2 else f"{'accelerate' if acc > 0 else 'brake'} {abs(acc):.1f} m/s^2"
        )
        return DecisionMeaning(index, i, j, k, acc, lateral, longitudinal)

    def _curvature(self, s: np.ndarray, total: np.ndarray) -> np.ndarray:
        """Each primitive's curvature at arc lengths ``s`` (n_lon, n) of paths ``total`` (n_lon, 1)
        long: (n_lat, n_lon, n)."""
        if self.profiles.shape[1] == 1:
            return np.broadcast_to(self.profiles[:, :1, None], (self.n_lat, *s.shape))
        frac = np.clip(s / np.maximum(total, 1e-9), 0.0, 1.0) * (self.profiles.shape[1] - 1)
        lo = np.minimum(np.floor(frac).astype(int), self.profiles.shape[1] - 2)
        w = frac - lo
        return self.profiles[:, lo] * (1 - w) + self.profiles[:, lo + 1] * w

    def _speeds(self, speed: float, t: np.ndarray) -> np.ndarray:
        return np.maximum(0.0, speed + self.longitudinal_accels[:, None] * t[None])  # (n_lon, n_steps)

    def trajectories(self, speed: float) -> np.ndarray:
        """Coarse trajectories of all decisions for the current speed (m/s): (size, n_steps, 3).
        Each 0.1 s step drives an arc of its primitive's curvature at the step's middle, in closed
        form (exact for the arcs)."""
        t = self.dt * np.arange(1, self.n_steps + 1)
        ds = self._speeds(speed, t) * self.dt  # (n_lon, n_steps) distance of each step
        arc = np.cumsum(ds, axis=1)
        k = self._curvature(arc - ds / 2, arc[:, -1:])  # (n_lat, n_lon, n_steps)
        turn = k * ds[None]
        heading = np.cumsum(turn, axis=-1)
        half = turn / 2  # half a step's heading change; sinc keeps the straight limit exact
        chord = ds[None] * np.sinc(half / np.pi)
        mid = heading - half
        x, y = np.cumsum(chord * np.cos(mid), -1), np.cumsum(chord * np.sin(mid), -1)
        return np.stack([x, y, heading], axis=-1).reshape(self.size, self.n_steps, 3)

    def accelerations(self, speed: float) -> np.ndarray:
        """The controls of every decision's coarse trajectory at this speed: (size, n_steps, 2)
        a_x (its speed profile's acceleration while the speed stays above zero) and a_y (speed^2
        times its path's curvature), m/s^2 in the car's own frame, unclipped."""
        t = self.dt * np.arange(self.n_steps)
        v = self._speeds(speed, t)  # (n_lon, n_steps)
        ax = np.where(v > 0, self.longitudinal_accels[:, None], 0.0)
        total = np.sum(self._speeds(speed, t + self.dt) * self.dt, axis=1, keepdims=True)
        ay = self._curvature(np.cumsum(v * self.dt, axis=1) - v * self.dt, total) * v[None] ** 2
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


def _path_text(k: float) -> str:
    """A curvature (1/m, left positive) in words; the two primitives nearest straight both keep the
    path, and the side tells them apart."""
    side = "left" if k > 0 else "right"
    return f"keep, drifting {side}" if abs(k) < KEEP_CURVATURE else f"{side}, radius {1 / abs(k):.0f} m"
