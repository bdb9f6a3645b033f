"""The serving core: load a checkpoint, warm up, run a batch. No web framework, no event loop:
the same object can run inside another serving engine unchanged."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

from model_core import (
    Actions,
    EditOptions,
    LateralShift,
    PlanOptions,
    Scene,
    WorldActionModel,
    load_checkpoint,
)
from model_core.calls import Cancelled

log = logging.getLogger("dwam.runner")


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


class ModelRunner:
    def __init__(self, checkpoint: str, device: str = "cpu", dtype: str = "auto") -> None:
        self.checkpoint, self.device, self.dtype = checkpoint, device, dtype
        self.engine: WorldActionModel | None = None

    def load(self) -> WorldActionModel:
        t = time.perf_counter()
        self.engine = load_checkpoint(self.checkpoint, device=self.device, dtype=self.dtype)
        log.info("loaded %s (%s) in %.2f s", self.checkpoint, self.engine.checkpoint_id, time.perf_counter() - t)
        return self.engine

    def warmup(self) -> None:
        assert self.engine is not None
        t = time.perf_counter()
        self.engine.warmup()
        log.info("warm-up took %.2f s", time.perf_counter() - t)

    def run(self, kind: str, items: list[WorkItem], cancelled: Cancelled | None = None) -> list[Any]:
        """Run one batch of one kind; returns one result per item, in order. An exception that
        concerns one item (bad input the schema could not catch) is returned in its place
        instead of failing its batch-mates: the batch is retried one item at a time.
        ``cancelled()`` is asked between editing rounds: True (nobody waits for any of the
        batch's answers) stops the batch with ``Abandoned``."""
        try:
            return self._run(kind, items, cancelled)
        except ValueError:
            if len(items) == 1:
                raise
        out: list[Any] = []
        for it in items:
            try:
                out.extend(self._run(kind, [it], cancelled))
            except Exception as e:  # noqa: BLE001 - handed back to that item's caller
                out.append(e)
        return out

    def _run(self, kind: str, items: list[WorkItem], cancelled: Cancelled | None) -> list[Any]:
        eng = self.engine
        assert eng is not None, "runner not loaded"
        works = [it.work for it in items]
        if any(KIND_OF[type(w)] != kind for w in works):
            raise ValueError(f"a {kind} batch holds other work")
        if kind == "plan":
            return eng.plan([w.scene for w in works], [w.options for w in works], cancelled=cancelled)
        if kind == "imagine":
            return eng.imagine(
                [w.scene for w in works],
                [w.actions for w in works],
                [w.options for w in works],
                decode=any(w.decode for w in works),
                cancelled=cancelled,
            )
        return eng.surprise(
            [w.scene for w in works],
            [w.factual for w in works],
            [w.counterfactuals for w in works],
            [w.options for w in works],
            pixel_l1=any(w.pixel_l1 for w in works),
            cancelled=cancelled,
        )


__all__ = ["KINDS", "ImagineWork", "ModelRunner", "PlanWork", "SurpriseWork", "WorkItem"]
