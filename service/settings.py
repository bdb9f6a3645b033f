"""Service settings from the environment (prefix ``DWAM_``) and the CLI (pydantic-settings)."""

from __future__ import annotations

import ipaddress
from pathlib import Path

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from model_core.calls import MAX_SAMPLES

ROOT = Path(__file__).resolve().parents[1]
LIST_MAX = 1024  # the most items a request's list may hold, whatever the settings (the schemas' bound)
DEFAULT_CHECKPOINT = ROOT / "checkpoints" / "default"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DWAM_", extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    checkpoint: Path = DEFAULT_CHECKPOINT
    device: str = "cpu"
    dtype: str = Field("auto", pattern="^(auto|bf16|fp32)$")
    # dynamic batching, per call kind; sizes count scenes
    max_batch_size: int = Field(16, ge=1, le=256)
    max_batch_rows: int = Field(64, ge=1, le=4096)  # model sequences per batch: samples, counterfactuals
    max_wait_ms: float = Field(5.0, ge=0, le=1000)
    max_pass_rows: int = Field(8, ge=1, le=4096)  # rows of one world-model pass; heavy work yields between passes
    queue_size: int = Field(64, ge=1, le=100_000)
    batching: bool = True  # False: every scene runs alone (for comparison)
    model_process: bool = False  # the model in a worker process of its own (``service.model_process``)
    model_nice: int = Field(10, ge=0, le=19)  # that worker's OS priority below the server's (nice)
    idle_trim_s: float = Field(2.0, ge=0, le=3600)  # idle this long after a batch: free memory back to the OS; 0 never
    busy_trim_s: float = Field(60.0, ge=0, le=3600)  # under load, free memory back at most this often; 0 never
    # limits
    max_body_bytes: int = Field(8 * 1024 * 1024, ge=1024)
    max_image_pixels: int = Field(1024 * 1024, ge=1)
    max_scenes: int = Field(16, ge=1, le=LIST_MAX)
    max_counterfactuals: int = Field(32, ge=1, le=LIST_MAX)
    max_samples: int = Field(MAX_SAMPLES, ge=1, le=MAX_SAMPLES)
    default_deadline_ms: float = Field(30_000, gt=0)
    # connections (service.server and the app middleware)
    header_timeout_s: float = Field(10.0, gt=0, le=3600)  # a request's headers, from connect or the last answer
    body_timeout_s: float = Field(20.0, gt=0, le=3600)  # a whole request body, from its first byte: 408
    max_header_bytes: int = Field(16 * 1024, ge=1024, le=1024 * 1024)  # all headers together: 431
    max_connections: int = Field(256, ge=1, le=100_000)  # open connections; past it new ones are closed
    keep_alive_s: float = Field(5.0, gt=0, le=3600)  # an idle keep-alive connection is closed after this
    drain_grace_s: float = Field(10.0, ge=0)
    api_key: SecretStr | None = None
    allow_remote_without_key: bool = False
    open_metrics: bool = False  # with an API key set: /metrics answers without it
    open_docs: bool = False  # with an API key set: /docs, /redoc and /openapi.json answer without it
    warmup: bool = True

    @model_validator(mode="after")
    def _every_request_fits_a_batch(self) -> Settings:
        # the row budget bounds a batch's memory only if no single scene's work is larger
        need = max(self.max_samples, self.max_counterfactuals + 1)
        if self.max_batch_rows < need:
            raise ValueError(
                f"max_batch_rows ({self.max_batch_rows}) must be at least {need}: max_samples ({self.max_samples}) "
                f"and max_counterfactuals + 1 ({self.max_counterfactuals + 1}) rows are one scene's work"
            )
        return self

    @model_validator(mode="after")
    def _refuse_unsafe(self) -> Settings:
        if self.api_key is not None and len(self.api_key.get_secret_value()) < 16:
            raise ValueError("api_key must be at least 16 characters")
        if not _is_loopback(self.host) and self.api_key is None and not self.allow_remote_without_key:
            raise ValueError(
                f"host {self.host!r} is reachable from other machines: set DWAM_API_KEY, or "
                "DWAM_ALLOW_REMOTE_WITHOUT_KEY=true to serve without one"
            )
        return self


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
