"""What the routes and the middleware share: settings, the runner, metrics, the batcher, readiness."""

from __future__ import annotations

from dataclasses import dataclass, field

from model_core import ModelSpec

from .batcher import Batcher
from .metrics import Metrics
from .runner import ModelRunner
from .settings import Settings


@dataclass
class ServiceState:
    settings: Settings
    runner: ModelRunner
    metrics: Metrics
    batcher: Batcher | None = None
    ready: bool = False
    draining: bool = False
    load_error: str | None = None
    active: int = 0  # requests being handled, probes and docs aside (the drain waits for them)
    tasks: list = field(default_factory=list)

    @property
    def spec(self) -> ModelSpec:
        """The model's description: what checks the requests and writes the answers (the model
        itself where this process runs it, else its config, tokenizers and card alone)."""
        assert self.runner.spec is not None
        return self.runner.spec
