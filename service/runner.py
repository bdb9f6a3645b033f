"""The serving core: load a checkpoint, warm up, run a batch. No web framework, no event loop:
the same object can run inside another serving engine unchanged."""

from __future__ import annotations

import logging
import time
from typing import Any

from model_core import ModelSpec, WorldActionModel, load_checkpoint, load_spec
from model_core.calls import Cancelled

from .calls import HANDLERS
from .work import WorkItem

log = logging.getLogger("dwam.runner")


class ModelRunner:
    def __init__(self, checkpoint: str, device: str = "cpu", dtype: str = "auto", pass_rows: int | None = None) -> None:
        self.checkpoint, self.device, self.dtype = checkpoint, device, dtype
        self.pass_rows = pass_rows  # the engine's world-model passes (``WorldActionModel.pass_rows``)
        self.engine: WorldActionModel | None = None  # the model, where this process runs it
        self.spec: ModelSpec | None = None  # what checks the requests and writes the answers

    def load(self) -> WorldActionModel:
        t = time.perf_counter()
        self.engine = load_checkpoint(self.checkpoint, device=self.device, dtype=self.dtype)
        self.engine.pass_rows = self.pass_rows
        self.spec = self.engine
        log.info("loaded %s (%s) in %.2f s", self.checkpoint, self.engine.checkpoint_id, time.perf_counter() - t)
        return self.engine

    def load_spec(self) -> ModelSpec:
        """The checkpoint's description alone, no weights: for a process whose model runs elsewhere
        (a worker process, Ray replicas)."""
        self.spec = load_spec(self.checkpoint, device=self.device, dtype=self.dtype)
        log.info("read %s (%s), no weights", self.checkpoint, self.spec.checkpoint_id)
        return self.spec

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
        assert self.engine is not None, "runner not loaded"
        works = [it.work for it in items]
        if any(w.kind != kind for w in works):
            raise ValueError(f"a {kind} batch holds other work")
        return HANDLERS[kind].predict(self.engine, works, cancelled)


__all__ = ["ModelRunner"]
