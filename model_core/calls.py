"""The engine's calls: their inputs (``Scene``, ``Actions``, ``LateralShift``), options
(``PlanOptions``, ``EditOptions``) and results, and the checks every call shares; an
``InputError`` names the field at fault. Options checked for a model (``checked_options``:
``CheckedPlanOptions``, ``CheckedEditOptions``) carry the scheduler their editing run uses, built
once, and are not checked again by the call that runs them.

Units and frames: ego frame at the current time, x forward, y left; metres, seconds, radians,
m/s and m/s^2.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from schedulers import DEFAULT_SCHEDULER, REGISTRY, RoundStats, Scheduler, make_scheduler

from .config import ModelConfig

MAX_ROUNDS = 30
MAX_SAMPLES = 16
# Candidate tokens are sampled at temperatures from this floor up; below it (0 included) they are
# the argmax, which is what sampling tends to as the temperature falls (and log-probabilities
# divided by a vanishing temperature would overflow).
MIN_TEMPERATURE = 1e-3
MAX_TEMPERATURE = 10.0

# The ego state's physical ranges, each component within +-: a road vehicle's speeds up to 70 m/s
# (252 km/h), accelerations and yaw rates well past what tyres give. The requests are checked
# against them, and the logs' and the closed loop's estimates are clipped to them (``ego_range``).
SPEED_MAX_MPS = 70.0
ACCEL_MAX_MPS2 = 15.0
YAW_RATE_MAX_RADPS = 3.0


def ego_range(velocity, acceleration, yaw_rate: float) -> tuple[np.ndarray, np.ndarray, float]:
    """An ego-state estimate clipped to the documented ranges (what a client should send)."""
    return (
        np.clip(np.asarray(velocity, dtype=np.float64), -SPEED_MAX_MPS, SPEED_MAX_MPS),
        np.clip(np.asarray(acceleration, dtype=np.float64), -ACCEL_MAX_MPS2, ACCEL_MAX_MPS2),
        float(np.clip(yaw_rate, -YAW_RATE_MAX_RADPS, YAW_RATE_MAX_RADPS)),
    )


def sampled(temperature: float) -> bool:
    """Whether candidates are drawn at this temperature (else they are the argmax)."""
    return temperature >= MIN_TEMPERATURE


Cancelled = Callable[[], bool]  # asked between editing rounds: True stops the call (``Abandoned``)


class Abandoned(Exception):
    """A call stopped between editing rounds because nobody waits for its answer any more."""


class InputError(ValueError):
    """Bad input to an engine call; ``field`` names where (for example ``scenes[1].frames``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass
class Scene:
    """One driving scene. Give ``frames`` (uint8 RGB (n_context_frames, H, W, 3), oldest first,
    the current frame last) or ``frame_tokens`` ((n_context_frames, tokens_per_frame) VQ ids)."""

    velocity: tuple[float, float]  # (vx, vy) m/s, ego frame
    acceleration: tuple[float, float] = (0.0, 0.0)  # (ax, ay) m/s^2, ego frame
    yaw_rate: float = 0.0  # rad/s, counter-clockwise positive
    command: str = "unknown"  # left | straight | right | unknown
    frames: Any = None
    frame_tokens: Any = None


@dataclass
class Actions:
    """An action sequence: exactly one of a trajectory ((40|8, 2|3) ego-frame poses), accelerations
    ((40, 2) a_x, a_y in m/s^2, instantaneous frame) or action tokens ((40,) ids)."""

    trajectory: Any = None
    accelerations: Any = None
    tokens: Any = None


@dataclass
class LateralShift:
    """A counterfactual: the factual trajectory moved ``offset_m`` metres left (negative: right),
    ramped in smoothly over the horizon."""

    offset_m: float


@dataclass
class PlanOptions:
    scheduler: str = DEFAULT_SCHEDULER
    scheduler_params: dict = field(default_factory=dict)
    rounds: int = 3
    decision: str | int = "argmax"  # "argmax" | "sample" (from the top-D) | a decision index
    top_d: int | None = None  # None: the config's top_d
    n_samples: int = 1
    decoding: str = "expectation"  # "expectation" | "mode_aware"
    temperature: float = 0.0  # below MIN_TEMPERATURE (0): candidates are the argmax; else sampled at it
    seed: int = 0
    return_probabilities: bool = False


@dataclass
class EditOptions:
    """Editing of the future visual block in ``imagine`` and ``surprise``."""

    scheduler: str = "full_replace"
    scheduler_params: dict = field(default_factory=dict)
    rounds: int = 1
    seed: int = 0


@dataclass
class CheckedPlanOptions(PlanOptions):
    """``PlanOptions`` checked for a model, with the scheduler built for them (``checked_options``)."""

    built: Scheduler | None = field(default=None, compare=False, repr=False)
    checked_for: ModelConfig | None = field(default=None, compare=False, repr=False)


@dataclass
class CheckedEditOptions(EditOptions):
    """``EditOptions`` checked, with the scheduler built for them (``checked_options``)."""

    built: Scheduler | None = field(default=None, compare=False, repr=False)
    checked_for: ModelConfig | None = field(default=None, compare=False, repr=False)


@dataclass
class PlanSample:
    decision_index: int
    decision_probability: float
    poses: np.ndarray  # (40, 3) x, y, heading at 0.1 .. 4.0 s
    navsim_poses: np.ndarray  # (8, 3) at 0.5 .. 4.0 s
    accelerations: np.ndarray  # (40, 2) a_x, a_y
    action_tokens: np.ndarray  # (40,)
    confidence: np.ndarray  # (40,) probability of each final token
    entropy: np.ndarray  # (40,) normalised entropy of each final distribution
    rounds: list[RoundStats]
    probabilities: np.ndarray | None = None  # (40, V) when asked for


@dataclass
class PlanResult:
    samples: list[PlanSample]
    decision_topk: list[tuple[int, float]]  # (index, probability), best first


@dataclass
class ImagineResult:
    future_tokens: np.ndarray  # (n_future_frames, tokens_per_frame)
    frames: np.ndarray | None  # uint8 (n_future_frames, H, W, 3) when decoded
    rounds: list[RoundStats]
    action_tokens: np.ndarray  # (40,) the conditioning actions' nearest tokens


@dataclass
class SurpriseResult:
    per_frame: np.ndarray  # (n_counterfactuals, n_future_frames) KL in nats, mean over the frame's tokens
    overall: np.ndarray  # (n_counterfactuals,) mean over frames
    pixel_l1: np.ndarray | None  # (n_counterfactuals,) mean |decoded factual - decoded counterfactual| / 255
    # with a scene head (``scene_head.judge``): each counterfactual's no_contact, time_on_road,
    # no_ttc and road_margin (n_counterfactuals,) against the cars and road it reads off the frames
    scene: dict[str, np.ndarray] | None = None
    # (n_counterfactuals,) the mean distance of each trajectory from the factual one over the 4 s, m,
    # as conditioned (the action tokens' trajectories)
    distance_m: np.ndarray | None = None
    risk: np.ndarray | None = None  # (n_counterfactuals,) P(unsafe) where calibrated (``risk``)


def per_request(options, n: int, cls):
    if options is None:
        return [cls() for _ in range(n)]
    if isinstance(options, cls):
        return [options] * n
    options = list(options)
    if len(options) != n:
        raise InputError("options", f"one options object per scene: {n} scenes, {len(options)} options")
    return options


def finite(v, where: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise InputError(where, "must be a number") from None
    if not np.isfinite(f):
        raise InputError(where, "must be finite")
    return f


def pair(v, where: str) -> tuple[float, float]:
    try:
        a, b = v
    except (TypeError, ValueError):
        raise InputError(where, "must be a pair of numbers") from None
    return finite(a, where), finite(b, where)


def check_plan_options(where: str, o: PlanOptions, cfg: ModelConfig) -> None:
    if isinstance(o.n_samples, bool) or not isinstance(o.n_samples, int) or not 1 <= o.n_samples <= MAX_SAMPLES:
        raise InputError(f"{where}.n_samples", f"must be an integer in [1, {MAX_SAMPLES}]")
    if isinstance(o.decision, bool) or not (o.decision in ("argmax", "sample") or isinstance(o.decision, int)):
        raise InputError(f"{where}.decision", "must be 'argmax', 'sample' or a decision index")
    if isinstance(o.decision, int) and not 0 <= o.decision < cfg.n_decisions:
        raise InputError(f"{where}.decision", f"decision index must lie in [0, {cfg.n_decisions})")
    if o.top_d is not None and not 1 <= o.top_d <= cfg.n_decisions:
        raise InputError(f"{where}.top_d", f"must lie in [1, {cfg.n_decisions}]")
    if o.decoding not in ("expectation", "mode_aware"):
        raise InputError(f"{where}.decoding", "must be 'expectation' or 'mode_aware'")
    if not np.isfinite(o.temperature) or not 0 <= o.temperature <= MAX_TEMPERATURE:
        raise InputError(f"{where}.temperature", f"must lie in [0, {MAX_TEMPERATURE:g}]")


def check_edit(where: str, scheduler: str, params: dict, rounds: int) -> Scheduler:
    """Rounds and scheduler checked; the scheduler built (errors name ``.scheduler`` for an unknown
    one, ``.scheduler_params`` for its parameters)."""
    if isinstance(rounds, bool) or not isinstance(rounds, int) or not 1 <= rounds <= MAX_ROUNDS:
        raise InputError(f"{where}.rounds", f"must be an integer in [1, {MAX_ROUNDS}], got {rounds!r}")
    try:
        return make_scheduler(scheduler, params)
    except (TypeError, ValueError) as e:
        known = isinstance(scheduler, str) and scheduler in REGISTRY
        raise InputError(f"{where}.scheduler_params" if known else f"{where}.scheduler", str(e)) from None


def checked_options(where: str, o, cfg: ModelConfig):
    """``PlanOptions`` or ``EditOptions`` checked for ``cfg`` (``InputError`` naming the field), as
    ``CheckedPlanOptions`` / ``CheckedEditOptions`` with their scheduler built: the same object
    where it was checked for this config already, so the edge checks and the engine runs."""
    if isinstance(o, CheckedPlanOptions | CheckedEditOptions) and o.checked_for == cfg:
        return o
    plan = isinstance(o, PlanOptions)
    if not plan and not isinstance(o, EditOptions):
        raise InputError(where, f"must be PlanOptions or EditOptions, got {type(o).__name__}")
    built = check_edit(where, o.scheduler, o.scheduler_params, o.rounds)
    if plan:
        check_plan_options(where, o, cfg)
    base = PlanOptions if plan else EditOptions
    kind = CheckedPlanOptions if plan else CheckedEditOptions
    return kind(**{f.name: getattr(o, f.name) for f in fields(base)}, built=built, checked_for=cfg)
