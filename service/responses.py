"""Answer schemas: closed (exactly the documented fields), each field described; the OpenAPI
document's responses and what schemathesis checks every answer against."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from .schemas import CLOSED


class DecisionOut(BaseModel):
    """A decision token: a lateral path primitive and a longitudinal speed profile."""

    model_config = CLOSED
    index: int = Field(description="the decision's index (GET /v1/model)")
    probability: float = Field(description="p(decision | scene)")
    lateral: str = Field(description="the path primitive, in words")
    longitudinal: str = Field(description="the speed profile, in words")
    curvature_per_m: float = Field(description="the path's curvature, 1/m, left positive")
    longitudinal_accel_mps2: float = Field(description="the profile's acceleration, m/s^2")


class RoundStatsOut(BaseModel):
    """One editing round."""

    model_config = CLOSED
    round_index: int = Field(description="1 for the first round")
    accept_ratio: float = Field(description="share of the tokens replaced this round")
    accepted_confidence: float | None = Field(description="mean probability of the replaced tokens' candidates")
    rejected_confidence: float | None = Field(description="mean probability of the kept tokens' candidates")
    mean_normalized_entropy: float = Field(description="mean normalised entropy of the predictions, in [0, 1]")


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


class Timings(BaseModel):
    """Where the time went, ms."""

    model_config = CLOSED
    queue_ms: float = Field(description="waiting for a batch")
    compute_ms: float = Field(description="the batch on the model")


class ModelId(BaseModel):
    """Which model answered."""

    model_config = CLOSED
    name: str = Field(description="the checkpoint's name")
    checkpoint: str = Field(description="the checkpoint's hash (sha256 of its manifest, 16 hex digits)")


class PlanResponse(BaseModel):
    """Plans, one result per scene, in the request's order."""

    model_config = CLOSED
    model: ModelId = Field(description="which model answered")
    results: list[PlanResultOut] = Field(description="one per scene")
    timings: Timings = Field(description="where the time went")


class ImagineResponse(BaseModel):
    """The imagined future."""

    model_config = CLOSED
    model: ModelId = Field(description="which model answered")
    frames_png: list[str] | None = Field(None, description="base64 PNG per future frame (return_frames)")
    frame_times_s: list[float] = Field(description="each future frame's time, s from now")
    visual_tokens: list[list[int]] | None = Field(None, description="token ids per future frame (return_tokens)")
    action_tokens: list[int] = Field(description="the action tokens imagined under")
    round_stats: list[RoundStatsOut] = Field(description="per editing round of the visual tokens")
    timings: Timings = Field(description="where the time went")


class SurpriseItem(BaseModel):
    """One counterfactual's surprise."""

    model_config = CLOSED
    index: int = Field(description="position in the request: counterfactuals first, then lateral_offsets")
    kind: Literal["counterfactual", "lateral_offset"] = Field(description="which list it came from")
    lateral_offset_m: float | None = Field(None, description="the offset, for a lateral_offset")
    surprise: float = Field(description="mean over future frames of the per-token KL, nats")
    per_frame: list[float] = Field(description="per future frame, nats")
    pixel_l1: float | None = Field(None, description="mean absolute pixel difference (pixel_l1)")


class SurpriseResponse(BaseModel):
    """Counterfactuals, riskiest first."""

    model_config = CLOSED
    model: ModelId = Field(description="which model answered")
    items: list[SurpriseItem] = Field(description="riskiest (highest surprise) first")
    frame_times_s: list[float] = Field(description="each future frame's time, s from now")
    timings: Timings = Field(description="where the time went")


class SchedulerOut(BaseModel):
    """A scheduler."""

    model_config = CLOSED
    description: str = Field(description="what it does")
    parameters: dict[str, dict] = Field(description="name -> {type, default, minimum, maximum}")


class DecisionsInfo(BaseModel):
    """The decision vocabulary's size."""

    model_config = CLOSED
    count: int = Field(description="decisions in all: lateral x longitudinal")
    lateral: int = Field(description="path primitives")
    longitudinal: int = Field(description="speed profiles")
    top_d: int = Field(description="decisions kept by default")


class Limits(BaseModel):
    """The server's request limits."""

    model_config = CLOSED
    max_scenes: int = Field(description="scenes per plan request")
    max_counterfactuals: int = Field(description="counterfactuals, and lateral offsets, per surprise request")
    max_samples: int = Field(description="n_samples")
    max_rounds: int = Field(description="rounds")
    max_body_bytes: int = Field(description="request body size")
    max_image_pixels: int = Field(description="pixels per frame")
    max_batch_size: int = Field(description="scenes per model batch")
    max_batch_rows: int = Field(description="model sequences (samples, counterfactuals) per batch")
    queue_size: int = Field(description="scenes waiting, per kind, before 429")


class ModelInfoResponse(BaseModel):
    """The loaded model and the server's limits."""

    model_config = CLOSED
    name: str = Field(description="the checkpoint's name")
    checkpoint: str = Field(description="the checkpoint's hash")
    device: str = Field(description="where the model runs")
    dtype: str = Field(description="the model's compute dtype")
    config: dict = Field(description="the model config (config.json's model)")
    config_version: int = Field(description="the config's format version (config.json's format_version)")
    card: dict = Field(description="the checkpoint's card")
    presets: list[str] = Field(description="the model presets this build knows")
    schedulers: dict[str, SchedulerOut] = Field(description="by name")
    default_scheduler: str = Field(description="the plan's default scheduler")
    decisions: DecisionsInfo = Field(description="the decision vocabulary")
    future_frame_times_s: list[float] = Field(description="each future frame's time, s from now")
    limits: Limits = Field(description="request limits")


class HealthResponse(BaseModel):
    """Liveness."""

    model_config = CLOSED
    status: Literal["ok"] = Field(description="always ok")


class ReadyResponse(BaseModel):
    """Readiness."""

    model_config = CLOSED
    status: Literal["ready", "loading", "failed", "draining"] = Field(description="ready only with a 200")
    checkpoint: str | None = Field(None, description="the checkpoint's hash, once ready")
    reason: str | None = Field(None, description="why loading failed")


class FieldProblem(BaseModel):
    """One bad field."""

    model_config = CLOSED
    field: str = Field(description="dotted path, such as body.scene.ego.velocity")
    message: str = Field(description="what is wrong with it")


class ErrorDetail(BaseModel):
    """What went wrong."""

    model_config = CLOSED
    type: Literal[
        "invalid_request",
        "unauthorized",
        "not_found",
        "method_not_allowed",
        "payload_too_large",
        "request_timeout",
        "overloaded",
        "unavailable",
        "deadline_exceeded",
        "internal",
        "http_error",
    ] = Field(description="machine-readable kind")
    message: str = Field(description="for people; never echoes the request")
    fields: list[FieldProblem] | None = Field(None, description="the bad fields (422)")


class ErrorResponse(BaseModel):
    """Every error answer."""

    model_config = CLOSED
    error: ErrorDetail = Field(description="what went wrong")
