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

log = logging.getLogger("dwam.runner")

KINDS = ("plan", "imagine", "surprise")


@dataclass
class WorkItem:
    """One scene's work. ``payload`` by kind:
    plan: (Scene, PlanOptions); imagine: (Scene, Actions | None, EditOptions, decode: bool);
    surprise: (Scene, Actions | None, list[Actions | LateralShift], EditOptions, pixel_l1: bool)."""

    kind: str
    payload: tuple
    deadline: float = float("inf")  # time.monotonic() by which it must start
    enqueued: float = field(default_factory=time.monotonic)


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

    def run(self, kind: str, items: list[WorkItem]) -> list[Any]:
        """Run one batch of one kind; returns one result per item, in order. An exception that
        concerns one item (bad input the schema could not catch) is returned in its place
        instead of failing its batch-mates: the batch is retried one item at a time."""
        try:
            return self._run(kind, items)
        except ValueError:
            if len(items) == 1:
                raise
        out: list[Any] = []
        for it in items:
            try:
                out.extend(self._run(kind, [it]))
            except Exception as e:  # noqa: BLE001 - handed back to that item's caller
                out.append(e)
        return out

    def _run(self, kind: str, items: list[WorkItem]) -> list[Any]:
        eng = self.engine
        assert eng is not None, "runner not loaded"
        if kind == "plan":
            return eng.plan([it.payload[0] for it in items], [it.payload[1] for it in items])
        if kind == "imagine":
            decode = any(it.payload[3] for it in items)
            return eng.imagine(
                [it.payload[0] for it in items],
                [it.payload[1] for it in items],
                [it.payload[2] for it in items],
                decode=decode,
            )
        if kind == "surprise":
            l1 = any(it.payload[4] for it in items)
            return eng.surprise(
                [it.payload[0] for it in items],
                [it.payload[1] for it in items],
                [it.payload[2] for it in items],
                [it.payload[3] for it in items],
                pixel_l1=l1,
            )
        raise ValueError(f"unknown call kind {kind!r}")


__all__ = ["KINDS", "ModelRunner", "WorkItem", "Scene", "Actions", "EditOptions", "PlanOptions", "LateralShift"]
