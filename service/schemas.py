"""Request schemas: strict, closed (unknown fields refused), finite numbers only (the answers'
schemas are in ``responses``).

Units and frames everywhere: the ego frame at the current time, x forward, y left; metres,
seconds, radians, m/s, m/s^2. Poses are at 0.1 .. 4.0 s (10 Hz) and, for NAVSIM, 0.5 .. 4.0 s.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

from model_core.calls import (
    ACCEL_MAX_MPS2,
    MAX_ROUNDS,
    SPEED_MAX_MPS,
    YAW_RATE_MAX_RADPS,
)
from schedulers import DEFAULT_SCHEDULER, REGISTRY

STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)
CLOSED = ConfigDict(extra="forbid")  # answers: exactly the documented fields


def contract(*, example: dict | None = None, exactly_one: tuple[str, ...] = (), nonempty_one: tuple[str, ...] = ()):
    """The strict config, with the rules a validator enforces written into the JSON schema so that
    clients and fuzzers see them: ``exactly_one`` fields (give one, never null: ``oneOf`` of
    ``required``), ``nonempty_one`` lists (at least one of them non-empty: ``anyOf``)."""

    def extra(schema: dict, cls) -> None:
        for name in exactly_one + nonempty_one:
            prop = schema["properties"][name]
            alts = [a for a in prop.pop("anyOf", []) if a.get("type") != "null"]
            if len(alts) == 1:
                prop.update(alts[0])
            elif alts:
                prop["anyOf"] = alts
            if prop.get("default", 0) is None:
                del prop["default"]
        if exactly_one:
            schema["oneOf"] = [{"required": [n]} for n in exactly_one]
        if nonempty_one:
            schema["anyOf"] = [{"required": [n], "properties": {n: {"minItems": 1}}} for n in nonempty_one]
        if example is not None:
            schema["examples"] = [example]

    return ConfigDict(**STRICT, json_schema_extra=extra)


def refuse_null(v):
    """For ``exactly_one`` fields: an explicit null is refused (the schema has no null there)."""
    if v is None:
        raise ValueError("must not be null; omit the field instead")
    return v


def check_exactly_one(model: BaseModel, names: tuple[str, ...]) -> None:
    if sum(n in model.model_fields_set for n in names) != 1:
        raise ValueError(f"give exactly one of {', '.join(names)}")


EXAMPLE_SCENE = {"frame_tokens": [[0] * 128] * 3, "ego": {"velocity": [12.0, 0.0]}, "command": "straight"}

# Physical ranges (the request limits): the ego state's are the model's (``model_core.calls``); a
# 4 s trajectory at 70 m/s stays within 300 m. Token ids are int32.
EXTENT_MAX_M = 300.0
INT32_MAX = 2**31 - 1
SEED_MAX = 2**53 - 1  # exact as a JSON number in every client


def integral(v):
    """JSON has one number type: 3.0 is the integer 3 (as JSON Schema's "integer" says); 3.5, "3"
    and true are not integers."""
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v


Int = Annotated[int, BeforeValidator(integral)]


def bounded_pair(bound: float, unit: str):
    """Two numbers, each within [-bound, bound]."""
    value = Annotated[float, Field(ge=-bound, le=bound, description=unit)]
    return Annotated[list[value], Field(min_length=2, max_length=2)]


Velocity = bounded_pair(SPEED_MAX_MPS, "m/s")
Acceleration = bounded_pair(ACCEL_MAX_MPS2, "m/s^2")
Coordinate = Annotated[float, Field(ge=-EXTENT_MAX_M, le=EXTENT_MAX_M, description="m (or rad for a heading)")]
TokenId = Annotated[int, Field(ge=0, le=INT32_MAX, description="token id"), BeforeValidator(integral)]
DEADLINE = Field(
    None,
    gt=0,
    le=600_000,
    description="ms from arrival by which the answer must have started; otherwise 504 (default: the "
    "server's default_deadline_ms)",
)
LATERAL_OFFSET_MAX_M = 15.0


class Ego(BaseModel):
    """The ego's motion now, in its own frame (x forward, y left)."""

    model_config = STRICT
    velocity: Velocity = Field(description=f"(vx, vy) in m/s, ego frame; each within +-{SPEED_MAX_MPS:g}")
    acceleration: Acceleration = Field(
        default_factory=lambda: [0.0, 0.0],
        description=f"(ax, ay) in m/s^2, ego frame; each within +-{ACCEL_MAX_MPS2:g}. An estimate beyond the range "
        "(a finite difference of positions, which a kinematic bicycle's slip angle makes jump when the wheel turns) "
        "belongs clipped to it: the model was trained on estimates so clipped",
    )
    yaw_rate: float = Field(
        0.0,
        ge=-YAW_RATE_MAX_RADPS,
        le=YAW_RATE_MAX_RADPS,
        description=f"rad/s, counter-clockwise positive; within +-{YAW_RATE_MAX_RADPS:g}",
    )


class SceneIn(BaseModel):
    """A scene: the camera history (oldest first, the current frame last) as base64 PNG/JPEG,
    or the VQ tokens of those frames; the ego state; a navigation command (NAVSIM order)."""

    model_config = contract(exactly_one=("frames", "frame_tokens"))
    frames: list[Annotated[str, Field(max_length=12_000_000, description="base64 PNG or JPEG")]] | None = Field(
        None, max_length=16, description="the context frames, oldest first, as base64 PNG or JPEG (RGB)"
    )
    frame_tokens: list[Annotated[list[TokenId], Field(max_length=4096)]] | None = Field(
        None, max_length=16, description="the context frames' VQ token ids, oldest first, one row per frame"
    )
    ego: Ego = Field(description="the ego's motion now")
    command: Literal["left", "straight", "right", "unknown"] = Field(
        "unknown", description="the navigation command (NAVSIM's driving command)"
    )

    refuse_null_ = field_validator("frames", "frame_tokens", mode="before")(refuse_null)

    @model_validator(mode="after")
    def _one_source(self) -> SceneIn:
        check_exactly_one(self, ("frames", "frame_tokens"))
        return self


class ActionsIn(BaseModel):
    """An action sequence, as exactly one of: a trajectory (40 poses at 10 Hz or NAVSIM's 8 at
    0.5 s; rows (x, y) or (x, y, heading)), accelerations (40 rows of a_x, a_y in m/s^2, the
    car's own frame), or action tokens (40 ids)."""

    model_config = contract(exactly_one=("trajectory", "accelerations", "tokens"))
    trajectory: list[Annotated[list[Coordinate], Field(min_length=2, max_length=3)]] | None = Field(
        None,
        max_length=40,
        description=f"40 poses at 0.1 .. 4.0 s or 8 at 0.5 .. 4.0 s, rows (x, y[, heading]) in m and rad, "
        f"ego frame; x and y within +-{EXTENT_MAX_M:g} m",
    )
    accelerations: list[Acceleration] | None = Field(
        None, max_length=40, description="40 rows (a_x, a_y) in m/s^2, the car's own frame, at 10 Hz"
    )
    tokens: list[TokenId] | None = Field(None, max_length=40, description="40 action token ids (see GET /v1/model)")

    refuse_null_ = field_validator("trajectory", "accelerations", "tokens", mode="before")(refuse_null)

    @model_validator(mode="after")
    def _one_kind(self) -> ActionsIn:
        check_exactly_one(self, ("trajectory", "accelerations", "tokens"))
        return self


def scheduler_variants(schema: dict, cls) -> None:
    """Each scheduler's own parameters (names, types, bounds) as an ``anyOf`` of variants, so the
    schema says which ``scheduler_params`` go with which ``scheduler``."""
    default = cls.model_fields["scheduler"].default
    variants = []
    for name, sched in sorted(REGISTRY.items()):
        params = {}
        for p, spec in sched.parameters().items():
            params[p] = {"type": spec["type"], "description": f"default {spec['default']}"}
            if spec["minimum"] is not None and math.isfinite(spec["minimum"]):
                params[p]["minimum"] = spec["minimum"]
            if spec["maximum"] is not None and math.isfinite(spec["maximum"]):
                params[p]["maximum"] = spec["maximum"]
        variant: dict = {
            "properties": {
                "scheduler": {"const": name},
                "scheduler_params": {"type": "object", "properties": params, "additionalProperties": False},
            }
        }
        if name != default:
            variant["required"] = ["scheduler"]
        variants.append(variant)
    schema["anyOf"] = variants
    schema["properties"]["scheduler"]["enum"] = sorted(REGISTRY)


class EditIn(BaseModel):
    """Editing options: a scheduler from ``GET /v1/model`` with its parameters, rounds, seed."""

    model_config = ConfigDict(**STRICT, json_schema_extra=scheduler_variants)
    scheduler: str = Field(DEFAULT_SCHEDULER, description="which tokens each editing round replaces")
    scheduler_params: dict[str, float | int] = Field(
        default_factory=dict, max_length=8, description="the scheduler's parameters (GET /v1/model lists them)"
    )
    rounds: Int = Field(3, ge=1, le=MAX_ROUNDS, description="editing rounds at most (a scheduler may stop earlier)")
    seed: Int = Field(0, ge=0, le=SEED_MAX, description="seed of the initial noise and of any sampling")

    @field_validator("scheduler")
    @classmethod
    def _known_scheduler(cls, v: str) -> str:
        if v not in REGISTRY:
            raise ValueError(f"unknown scheduler; known: {sorted(REGISTRY)}")
        return v


class VisualEditIn(EditIn):
    """Editing options of the future frames' visual tokens."""

    scheduler: str = Field("full_replace", description="which tokens each editing round replaces")
    rounds: Int = Field(1, ge=1, le=MAX_ROUNDS, description="editing rounds at most")
