"""The service's typed work: one scene's checked call, as ``handlers`` decode it and the batcher
queues it; batches hold items of one kind."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from model_core import Actions, EditOptions, LateralShift, PlanOptions, Scene


@dataclass
class PlanWork:
    scene: Scene
    options: PlanOptions


@dataclass
class ImagineWork:
    scene: Scene
    actions: Actions | None  # None: the model's own plan
    options: EditOptions
    decode: bool  # decode the imagined frames to pixels


@dataclass
class SurpriseWork:
    scene: Scene
    factual: Actions | None  # None: the model's own plan
    counterfactuals: list[Actions | LateralShift]
    options: EditOptions
    pixel_l1: bool


Work = PlanWork | ImagineWork | SurpriseWork
KIND_OF: dict[type, str] = {PlanWork: "plan", ImagineWork: "imagine", SurpriseWork: "surprise"}
KINDS = tuple(KIND_OF.values())


@dataclass
class WorkItem:
    """One scene's work, as queued: batches hold items of one kind."""

    work: Work
    deadline: float = float("inf")  # time.monotonic() by which it must start
    enqueued: float = field(default_factory=time.monotonic)

    @property
    def kind(self) -> str:
        return KIND_OF[type(self.work)]

    @property
    def rows(self) -> int:
        """The sequences the model runs for it: a plan's samples, a surprise's factual and
        counterfactuals, one imagined future."""
        w = self.work
        if isinstance(w, PlanWork):
            return w.options.n_samples
        if isinstance(w, SurpriseWork):
            return 1 + len(w.counterfactuals)
        return 1
