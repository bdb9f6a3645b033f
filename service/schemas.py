"""Request and response schemas: strict, closed (unknown fields refused), finite numbers only.

Units and frames everywhere: the ego frame at the current time, x forward, y left; metres,
seconds, radians, m/s, m/s^2. Poses are at 0.1 .. 4.0 s (10 Hz) and, for NAVSIM, 0.5 .. 4.0 s.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from model_core.engine import MAX_ROUNDS, MAX_SAMPLES
from schedulers import DEFAULT_SCHEDULER, REGISTRY, make_scheduler

STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


def strict_with_example(example: dict) -> ConfigDict:
    """The strict config, with a request example for the OpenAPI document."""
    return ConfigDict(**STRICT, json_schema_extra={"examples": [example]})


EXAMPLE_SCENE = {"frame_tokens": [[0] * 128] * 3, "ego": {"velocity": [12.0, 0.0]}, "command": "straight"}

# Physical ranges (the request limits; one place). A road vehicle: speeds up to 70 m/s (252 km/h),
# accelerations and yaw rates well past what tyres give; a 4 s trajectory at 70 m/s stays within
# 300 m. Token ids are int32.
SPEED_MAX_MPS = 70.0
ACCEL_MAX_MPS2 = 15.0
YAW_RATE_MAX_RADPS = 3.0
EXTENT_MAX_M = 300.0
INT32_MAX = 2**31 - 1
SEED_MAX = 2**53 - 1  # exact as a JSON number in every client


def bounded_pair(bound: float, unit: str):
    """Two numbers, each within [-bound, bound]."""
    value = Annotated[float, Field(ge=-bound, le=bound, description=unit)]
    return Annotated[list[value], Field(min_length=2, max_length=2)]


Velocity = bounded_pair(SPEED_MAX_MPS, "m/s")
Acceleration = bounded_pair(ACCEL_MAX_MPS2, "m/s^2")
Coordinate = Annotated[float, Field(ge=-EXTENT_MAX_M, le=EXTENT_MAX_M)]
TokenId = Annotated[int, Field(ge=0, le=INT32_MAX)]


class Ego(BaseModel):
    model_config = STRICT
    velocity: Velocity = Field(description=f"(vx, vy) in m/s, ego frame; each within +-{SPEED_MAX_MPS:g}")
    acceleration: Acceleration = Field(
        default_factory=lambda: [0.0, 0.0],
        description=f"(ax, ay) in m/s^2, ego frame; each within +-{ACCEL_MAX_MPS2:g}",
    )
    yaw_rate: float = Field(
        0.0,
        ge=-YAW_RATE_MAX_RADPS,
        le=YAW_RATE_MAX_RADPS,
        description="rad/s, counter-clockwise positive",
    )


class SceneIn(BaseModel):
    """A scene: the camera history (oldest first, the current frame last) as base64 PNG/JPEG,
    or the VQ tokens of those frames; the ego state; a navigation command (NAVSIM order)."""

    model_config = STRICT
    frames: list[Annotated[str, Field(max_length=12_000_000)]] | None = Field(None, max_length=16)
    frame_tokens: list[Annotated[list[TokenId], Field(max_length=4096)]] | None = Field(None, max_length=16)
    ego: Ego
    command: Literal["left", "straight", "right", "unknown"] = "unknown"

    @model_validator(mode="after")
    def _one_source(self) -> SceneIn:
        if (self.frames is None) == (self.frame_tokens is None):
            raise ValueError("give exactly one of frames or frame_tokens")
        return self


class ActionsIn(BaseModel):
    """An action sequence, as exactly one of: a trajectory (40 poses at 10 Hz or NAVSIM's 8 at
    0.5 s; rows (x, y) or (x, y, heading)), accelerations (40 rows of a_x, a_y in m/s^2, the
    car's own frame), or action tokens (40 ids)."""

    model_config = STRICT
    trajectory: list[Annotated[list[Coordinate], Field(min_length=2, max_length=3)]] | None = Field(
        None, max_length=40, description=f"(x, y[, heading]) in m and rad; x and y within +-{EXTENT_MAX_M:g} m"
    )
    accelerations: list[Acceleration] | None = Field(None, max_length=40)
    tokens: list[TokenId] | None = Field(None, max_length=40)

    @model_validator(mode="after")
    def _one_kind(self) -> ActionsIn:
        if sum(x is not None for x in (self.trajectory, self.accelerations, self.tokens)) != 1:
            raise ValueError("give exactly one of trajectory, accelerations or tokens")
        return self


class EditIn(BaseModel):
    """Editing options: a scheduler from ``GET /v1/model`` with its parameters, rounds, seed."""

    model_config = STRICT
    scheduler: str = DEFAULT_SCHEDULER
    scheduler_params: dict[str, float | int] = Field(default_factory=dict, max_length=8)
    rounds: int = Field(3, ge=1, le=MAX_ROUNDS)
    seed: int = Field(0, ge=0, le=SEED_MAX)

    @field_validator("scheduler")
    @classmethod
    def _known_scheduler(cls, v: str) -> str:
        if v not in REGISTRY:
            raise ValueError(f"unknown scheduler; known: {sorted(REGISTRY)}")
        return v

    @field_validator("scheduler_params")
    @classmethod
    def _valid_params(cls, v: dict, info: ValidationInfo) -> dict:
        name = info.data.get("scheduler")
        if name is not None:
            make_scheduler(name, v)  # ValueError naming the parameter and its bounds
        return v


class VisualEditIn(EditIn):
    scheduler: str = "full_replace"
    rounds: int = Field(1, ge=1, le=MAX_ROUNDS)


class PlanOptionsIn(EditIn):
    decision: Literal["argmax", "sample"] | TokenId = Field(
        "argmax", description="argmax, sample from the top-D, or a decision index (see GET /v1/model)"
    )
    top_d: int | None = Field(None, ge=1, le=INT32_MAX)
    n_samples: int = Field(1, ge=1, le=MAX_SAMPLES)
    decoding: Literal["expectation", "mode_aware"] = "expectation"
    temperature: float = Field(0.0, ge=0.0, le=10.0, description="0: argmax candidates; >0: sampled")


class PlanInclude(BaseModel):
    model_config = STRICT
    tokens: bool = False
    round_stats: bool = True
    probabilities: bool = Field(False, description="per token, the 8 most probable action tokens")


class PlanRequest(BaseModel):
    model_config = strict_with_example(
        {
            "scene": EXAMPLE_SCENE,
            "options": {"scheduler": "replace_confidence", "rounds": 3, "seed": 7},
        }
    )
    scene: SceneIn | None = None
    scenes: list[SceneIn] | None = Field(None, min_length=1, max_length=1024)
    options: PlanOptionsIn = Field(default_factory=PlanOptionsIn)
    include: PlanInclude = Field(default_factory=PlanInclude)
    deadline_ms: float | None = Field(None, gt=0, le=600_000)

    @model_validator(mode="after")
    def _scene_or_scenes(self) -> PlanRequest:
        if (self.scene is None) == (self.scenes is None):
            raise ValueError("give exactly one of scene or scenes")
        return self

    def all_scenes(self) -> list[SceneIn]:
        return [self.scene] if self.scene is not None else list(self.scenes or [])


class ImagineRequest(BaseModel):
    model_config = strict_with_example(
        {
            "scene": EXAMPLE_SCENE,
            "actions": {"accelerations": [[0.0, 0.0]] * 40},
        }
    )
    scene: SceneIn
    actions: ActionsIn | None = Field(None, description="omit to imagine the model's own plan")
    options: VisualEditIn = Field(default_factory=VisualEditIn)
    return_frames: bool = True
    return_tokens: bool = False
    deadline_ms: float | None = Field(None, gt=0, le=600_000)


class SurpriseRequest(BaseModel):
    model_config = strict_with_example(
        {
            "scene": EXAMPLE_SCENE,
            "lateral_offsets": [-3.0, -1.5, 1.5, 3.0],
        }
    )
    scene: SceneIn
    factual: ActionsIn | None = Field(None, description="omit to use the model's own plan")
    counterfactuals: list[ActionsIn] = Field(default_factory=list, max_length=1024)
    lateral_offsets: list[Annotated[float, Field(ge=-15.0, le=15.0)]] = Field(
        default_factory=list, max_length=1024, description="metres left (+) / right (-) of the factual trajectory"
    )
    options: VisualEditIn = Field(default_factory=VisualEditIn)
    pixel_l1: bool = False
    deadline_ms: float | None = Field(None, gt=0, le=600_000)

    @model_validator(mode="after")
    def _something_to_compare(self) -> SurpriseRequest:
        if not self.counterfactuals and not self.lateral_offsets:
            raise ValueError("give counterfactuals or lateral_offsets (or both)")
        return self


# ----------------------------------------------------------------------------- responses
class DecisionOut(BaseModel):
    index: int
    probability: float
    lateral: str
    longitudinal: str
    curvature_per_m: float
    longitudinal_accel_mps2: float


class RoundStatsOut(BaseModel):
    round_index: int
    accept_ratio: float
    accepted_confidence: float | None
    rejected_confidence: float | None
    mean_normalized_entropy: float


class TokenTopK(BaseModel):
    tokens: list[int]
    probabilities: list[float]


class PlanSampleOut(BaseModel):
    poses: list[list[float]] = Field(description="40 x (x, y, heading) at 0.1 .. 4.0 s")
    navsim_poses: list[list[float]] = Field(description="8 x (x, y, heading) at 0.5 .. 4.0 s")
    accelerations: list[list[float]] = Field(description="40 x (a_x, a_y), m/s^2, the car's own frame")
    decision: DecisionOut
    confidence: list[float]
    entropy: list[float] = Field(description="normalised entropy of each token's distribution, in [0, 1]")
    rounds_used: int
    round_stats: list[RoundStatsOut] | None = None
    action_tokens: list[int] | None = None
    probabilities: list[TokenTopK] | None = None


class PlanResultOut(BaseModel):
    samples: list[PlanSampleOut]
    decision_topk: list[DecisionOut]


class Timings(BaseModel):
    queue_ms: float
    compute_ms: float


class ModelId(BaseModel):
    name: str
    checkpoint: str


class PlanResponse(BaseModel):
    model: ModelId
    results: list[PlanResultOut]
    timings: Timings


class ImagineResponse(BaseModel):
    model: ModelId
    frames_png: list[str] | None = Field(None, description="base64 PNG per future frame")
    frame_times_s: list[float]
    visual_tokens: list[list[int]] | None = None
    action_tokens: list[int]
    round_stats: list[RoundStatsOut]
    timings: Timings


class SurpriseItem(BaseModel):
    index: int = Field(description="position in the request: counterfactuals first, then lateral_offsets")
    kind: Literal["counterfactual", "lateral_offset"]
    lateral_offset_m: float | None = None
    surprise: float = Field(description="mean over future frames of the per-token KL, nats")
    per_frame: list[float]
    pixel_l1: float | None = None


class SurpriseResponse(BaseModel):
    model: ModelId
    items: list[SurpriseItem] = Field(description="riskiest (highest surprise) first")
    frame_times_s: list[float]
    timings: Timings
