"""The service's typed work: one scene's checked call, as a call kind's ``decode`` makes it
(``service.calls``) and the batcher queues it; batches hold items of one kind."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

KINDS = ("plan", "imagine", "surprise")


class Work(Protocol):
    """What every call kind's work (``PlanWork``, ``ImagineWork``, ``SurpriseWork``) tells the queue."""

    kind: ClassVar[str]

    @property
    def rows(self) -> int:
        """The sequences the model runs for it (what a batch's size counts)."""
        ...


@dataclass
class WorkItem:
    """One scene's work, as queued: batches hold items of one kind."""

    work: Work
    deadline: float = float("inf")  # time.monotonic() by which it must start
    enqueued: float = field(default_factory=time.monotonic)

    @property
    def kind(self) -> str:
        return self.work.kind

    @property
    def rows(self) -> int:
        return self.work.rows
