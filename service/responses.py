"""Answer schemas: closed (exactly the documented fields), each field described; the OpenAPI
document's responses and what schemathesis checks every answer against."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from .schemas import CLOSED


class RoundStatsOut(BaseModel):
    """One editing round."""

    model_config = CLOSED
    round_index: int = Field(description="1 for the first round")
    accept_ratio: float = Field(description="share of the tokens replaced this round")
    accepted_confidence: float | None = Field(description="mean probability of the replaced tokens' candidates")
    rejected_confidence: float | None = Field(description="mean probability of the kept tokens' candidates")
    mean_normalized_entropy: float = Field(description="mean normalised entropy of the predictions, in [0, 1]")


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
