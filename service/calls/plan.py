"""``POST /v1/plan``: its request and answer schemas, its work, its decode and encode (``PlanHandler``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, Field, field_validator, model_validator

from model_core import InputError, ModelSpec, PlanOptions, WorldActionModel
from model_core.calls import MAX_SAMPLES, MAX_TEMPERATURE, MIN_TEMPERATURE, Cancelled, PlanResult
from model_core.inputs import CheckedScene

from ..responses import ModelId, RoundStatsOut, Timings
from ..schemas import (
    CLOSED,
    DEADLINE,
    EXAMPLE_SCENE,
    INT32_MAX,
    STRICT,
    EditIn,
    Int,
    SceneIn,
    check_exactly_one,
    contract,
    integral,
    refuse_null,
)
from ..settings import LIST_MAX, Settings
from .common import FieldError, rebase, rounded, to_scene

# ----------------------------------------------------------------------------- request


class PlanOptionsIn(EditIn):
    """Planning options: the editing options, and how the decision and the candidates are chosen."""

    decision: (
        Literal["argmax", "sample"]
        | Annotated[int, Field(ge=0, le=INT32_MAX, description="decision index"), BeforeValidator(integral)]
    ) = Field("argmax", description="argmax, sample from the top-D, or a decision index (see GET /v1/model)")
    top_d: Annotated[int, Field(ge=1, le=INT32_MAX), BeforeValidator(integral)] | None = Field(
        None, description="decisions kept for sampling and for decision_topk (default: the model's)"
    )
    n_samples: Int = Field(1, ge=1, le=MAX_SAMPLES, description="trajectories per scene")
    decoding: Literal["expectation", "mode_aware"] = Field(
        "expectation", description="how a token's distribution becomes a control: its mean, or its main mode's"
    )
    temperature: float = Field(
        0.0,
        ge=0.0,
        le=MAX_TEMPERATURE,
        description=f"the candidate tokens' sampling temperature; below {MIN_TEMPERATURE:g} (0 included) the "
        "candidates are the argmax",
    )


class PlanInclude(BaseModel):
    """Optional parts of a plan's answer."""

    model_config = STRICT
    tokens: bool = Field(False, description="the 40 action token ids")
    round_stats: bool = Field(True, description="per editing round: accept ratio, confidences, entropy")
    probabilities: bool = Field(False, description="per token, the 8 most probable action tokens")


class PlanRequest(BaseModel):
    """One scene (``scene``) or several (``scenes``) to plan from."""

    model_config = contract(
        example={"scene": EXAMPLE_SCENE, "options": {"scheduler": "replace_confidence", "rounds": 3, "seed": 7}},
        exactly_one=("scene", "scenes"),
    )
    scene: SceneIn | None = Field(None, description="one scene")
    scenes: list[SceneIn] | None = Field(
        None, min_length=1, max_length=LIST_MAX, description="several scenes, answered in order (at most max_scenes)"
    )
    options: PlanOptionsIn = Field(default_factory=PlanOptionsIn, description="planning options")
    include: PlanInclude = Field(default_factory=PlanInclude, description="optional parts of the answer")
    deadline_ms: float | None = DEADLINE

    refuse_null_ = field_validator("scene", "scenes", mode="before")(refuse_null)

    @model_validator(mode="after")
    def _scene_or_scenes(self) -> PlanRequest:
        check_exactly_one(self, ("scene", "scenes"))
        return self

    def all_scenes(self) -> list[SceneIn]:
        return [self.scene] if self.scene is not None else list(self.scenes or [])

    def scene_fields(self) -> list[str]:
        """Each of ``all_scenes``' field path, for errors: ``body.scene`` or ``body.scenes[i]``."""
        if self.scene is not None:
            return ["body.scene"]
        return [f"body.scenes[{i}]" for i in range(len(self.scenes or []))]


# ----------------------------------------------------------------------------- answer


class DecisionOut(BaseModel):
    """A decision token: a lateral path primitive and a longitudinal speed profile."""

    model_config = CLOSED
    index: int = Field(description="the decision's index (GET /v1/model)")
    probability: float = Field(description="p(decision | scene)")
    lateral: str = Field(description="the path primitive, in words")
    longitudinal: str = Field(description="the speed profile, in words")
    curvature_per_m: float = Field(description="the path's curvature, 1/m, left positive")
    longitudinal_accel_mps2: float = Field(description="the profile's acceleration, m/s^2")


class TokenTopK(BaseModel):
    """The most probable action tokens at one position."""

    model_config = CLOSED
    tokens: list[int] = Field(description="token ids, most probable first")
    probabilities: list[float] = Field(description="their probabilities")


class PlanSampleOut(BaseModel):
    """One planned trajectory."""

    model_config = CLOSED
    poses: list[list[float]] = Field(description="40 x (x, y, heading) at 0.1 .. 4.0 s; m and rad, ego frame")
    navsim_poses: list[list[float]] = Field(description="8 x (x, y, heading) at 0.5 .. 4.0 s")
    accelerations: list[list[float]] = Field(description="40 x (a_x, a_y), m/s^2, the car's own frame")
    decision: DecisionOut = Field(description="the decision the actions were planned under")
    confidence: list[float] = Field(description="probability of each final action token")
    entropy: list[float] = Field(description="normalised entropy of each token's distribution, in [0, 1]")
    rounds_used: int = Field(description="editing rounds run")
    round_stats: list[RoundStatsOut] | None = Field(None, description="per round (include.round_stats)")
    action_tokens: list[int] | None = Field(None, description="the 40 action token ids (include.tokens)")
    probabilities: list[TokenTopK] | None = Field(None, description="per token (include.probabilities)")


class PlanResultOut(BaseModel):
    """A scene's plans."""

    model_config = CLOSED
    samples: list[PlanSampleOut] = Field(description="n_samples trajectories")
    decision_topk: list[DecisionOut] = Field(description="the top-D decisions, most probable first")


class PlanResponse(BaseModel):
    """Plans, one result per scene, in the request's order."""

    model_config = CLOSED
    model: ModelId = Field(description="which model answered")
    results: list[PlanResultOut] = Field(description="one per scene")
    timings: Timings = Field(description="where the time went")


# ----------------------------------------------------------------------------- work, decode, encode


@dataclass
class PlanWork:
    kind: ClassVar[str] = "plan"
    scene: CheckedScene
    options: PlanOptions

    @property
    def rows(self) -> int:
        return self.options.n_samples  # its samples


TOPK_PROBABILITIES = 8


def checked_plan_options(o: PlanOptionsIn, include: PlanInclude, field: str, engine: ModelSpec) -> PlanOptions:
    """``plan_options`` plus the model's checks (scheduler and its parameters, decision index,
    top-D), errors naming the request's field; the scheduler built once, here."""
    try:
        return engine.check_options(plan_options(o, include))
    except InputError as e:
        raise rebase(e, "options", field) from None


def plan_options(o: PlanOptionsIn, include: PlanInclude) -> PlanOptions:
    return PlanOptions(
        scheduler=o.scheduler,
        scheduler_params=dict(o.scheduler_params),
        rounds=o.rounds,
        decision=o.decision,
        top_d=o.top_d,
        n_samples=o.n_samples,
        decoding=o.decoding,
        temperature=o.temperature,
        seed=o.seed,
        return_probabilities=include.probabilities,
    )


def decision_out(engine: ModelSpec, index: int, probability: float) -> dict:
    m = engine.decisions.meaning(index)
    return {
        "index": index,
        "probability": round(float(probability), 6),
        "lateral": m.lateral,
        "longitudinal": m.longitudinal,
        "curvature_per_m": round(m.curvature_per_m, 5),
        "longitudinal_accel_mps2": round(m.longitudinal_accel_mps2, 3),
    }


def plan_result_out(engine: ModelSpec, r: PlanResult, include: PlanInclude) -> dict:
    samples = []
    for s in r.samples:
        out = {
            "poses": rounded(s.poses),
            "navsim_poses": rounded(s.navsim_poses),
            "accelerations": rounded(s.accelerations),
            "decision": decision_out(engine, s.decision_index, s.decision_probability),
            "confidence": rounded(s.confidence),
            "entropy": rounded(s.entropy),
            "rounds_used": len(s.rounds),
        }
        if include.round_stats:
            out["round_stats"] = [st.to_dict() for st in s.rounds]
        if include.tokens:
            out["action_tokens"] = s.action_tokens.tolist()
        if include.probabilities and s.probabilities is not None:
            top = np.argsort(-s.probabilities, axis=-1)[:, :TOPK_PROBABILITIES]
            out["probabilities"] = [
                {"tokens": t.tolist(), "probabilities": rounded(s.probabilities[i, t], 6)} for i, t in enumerate(top)
            ]
        samples.append(out)
    return {"samples": samples, "decision_topk": [decision_out(engine, k, p) for k, p in r.decision_topk]}


class PlanHandler:
    kind: ClassVar[str] = "plan"
    request: ClassVar[type[BaseModel]] = PlanRequest
    heavy_encode: ClassVar[bool] = False  # encode off the event loop (PNG encoding)

    def scenes(self, body: PlanRequest) -> list[SceneIn]:
        return body.all_scenes()

    def decode(self, body: PlanRequest, spec: ModelSpec, settings: Settings) -> list[PlanWork]:
        scenes_in = self.scenes(body)
        if len(scenes_in) > settings.max_scenes:
            raise FieldError("body.scenes", f"at most {settings.max_scenes} scenes per request")
        if body.options.n_samples > settings.max_samples:
            raise FieldError("body.options.n_samples", f"at most {settings.max_samples}")
        opts = checked_plan_options(body.options, body.include, "body.options", spec)
        pairs = zip(scenes_in, body.scene_fields(), strict=True)
        return [PlanWork(to_scene(s, f, spec, settings.max_image_pixels), opts) for s, f in pairs]

    def predict(self, engine: WorldActionModel, works: list[PlanWork], cancelled: Cancelled | None = None) -> list:
        return engine.plan([w.scene for w in works], [w.options for w in works], cancelled=cancelled)

    def encode(self, spec: ModelSpec, body: PlanRequest, results: list) -> dict[str, Any]:
        return {"results": [plan_result_out(spec, r, body.include) for r in results]}

    def round_stats(self, result) -> list:
        """Each editing run's per-round stats (the rounds metrics): one per sample."""
        return [s.rounds for s in result.samples]
