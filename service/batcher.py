"""Dynamic batching per call kind on an asyncio loop, model work on one model thread.

Each kind has a bounded queue. A collector takes the first waiting item and everything queued behind
it, up to ``max_batch_size`` items and ``max_batch_rows`` model sequences (a surprise with 32
counterfactuals is 33 rows, so heavy requests are not batched into one slower than running them
apart). While the model thread is busy it also waits up to ``max_wait_ms`` for more; while it is
idle it starts at once, so a lone request pays no batching delay, unless callers of the last batch
of its kind are likely on their way back (``_coming_back``: it waits for as many as that batch held
plus those waiting when it ended, at most ``max_wait_ms`` or a quarter of one batch's compute time,
the longer). It drops items whose caller has gone or whose deadline has passed (answering them) and
runs the batch on the model (``LocalModel``: one model thread in this process, ``ModelThread``; or
``model_process.ModelProcess``: the same in a worker process): plans before imagined futures before
surprises, and a running batch yields to the more urgent ones waiting between its editing rounds and
its passes (the engine's ``pass_rows``), so light plans behind a heavy surprise wait one pass of it,
not all of it. A full queue refuses at once (``QueueFull``), so overload is answered quickly. Once
the model has been idle for ``idle_trim_s`` after a batch, the heap's free memory goes back to the
OS (``release_memory``): a heavy batch's peak is not held for good, and steady load is not slowed.
Under load that never leaves the model idle, the heap is trimmed at most every ``busy_trim_s``
between batches (a few milliseconds on the model thread), so what mixed traffic frees and
fragments is returned too.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from model_core.runtime import release_memory

from .model_thread import ModelThread
from .runner import ModelRunner
from .work import KINDS, WorkItem

PRIORITY = {"plan": 1, "imagine": 2, "surprise": 3}  # on the model thread; 0 is loading and upkeep
RETURN_WAIT_SHARE = 0.25  # of one batch's compute time: the longest an idle model waits for callers coming back


class QueueFull(Exception):
    def __init__(self, kind: str, retry_after_s: float) -> None:
        super().__init__(f"the {kind} queue is full")
        self.kind, self.retry_after_s = kind, retry_after_s


class DeadlineExceeded(Exception):
    pass


class Draining(Exception):
    """The server is shutting down and the drain grace has passed."""


class Model(Protocol):
    """What runs the batches: ``LocalModel`` or ``model_process.ModelProcess``."""

    def load(self, warmup: bool) -> concurrent.futures.Future: ...

    def run(
        self, priority: int, kind: str, items: list[WorkItem], answered: Callable[[], bool]
    ) -> concurrent.futures.Future: ...

    def notify(self, fut: concurrent.futures.Future, answered: Callable[[], bool]) -> None: ...

    def trim(self) -> concurrent.futures.Future: ...

    def shutdown(self) -> None: ...


class LocalModel:
    """The runner on one model thread of this process (``ModelThread``)."""

    def __init__(self, runner: ModelRunner) -> None:
        self.runner, self.thread = runner, ModelThread()

    def load(self, warmup: bool) -> concurrent.futures.Future:
        def load() -> None:
            self.runner.load()
            if warmup:
                self.runner.warmup()

        return self.thread.submit(load)

    def run(
        self, priority: int, kind: str, items: list[WorkItem], answered: Callable[[], bool]
    ) -> concurrent.futures.Future:
        """``runner.run`` at ``priority``; between its editing rounds and passes the more urgent
        batches waiting run first (a yield point), then it stops if ``answered()`` (every caller
        of the batch has its answer: a 504, a client gone, the drain)."""

        def between() -> bool:
            self.thread.run_waiting(priority)
            return answered()

        return self.thread.submit_at(priority, self.runner.run, kind, items, between)

    def notify(self, fut: concurrent.futures.Future, answered: Callable[[], bool]) -> None:
        pass  # the model thread asks ``answered`` itself

    def trim(self) -> concurrent.futures.Future:
        return self.thread.submit_at(0, release_memory)

    def shutdown(self) -> None:
        self.thread.shutdown(wait=True)


@dataclass
class _Entry:
    item: WorkItem
    future: asyncio.Future


def _all_answered(entries: list[_Entry]):
    futures = [e.future for e in entries]
    return lambda: all(f.done() for f in futures)


class Batcher:
    def __init__(
        self,
        runner: ModelRunner,
        *,
        max_batch_size: int,
        max_wait_ms: float,
        queue_size: int,
        on_batch: Callable[[str, int, float, list], None] | None = None,
        max_batch_rows: int = 1 << 30,
        idle_trim_s: float = 0.0,
        busy_trim_s: float = 0.0,
        model: Model | None = None,
    ) -> None:
        self.runner = runner
        self.model: Model = model or LocalModel(runner)
        self.max_batch_size, self.max_wait_s, self.queue_size = max_batch_size, max_wait_ms / 1e3, queue_size
        self.max_batch_rows = max_batch_rows  # the model's sequences per batch (WorkItem.rows)
        self.held: dict[str, _Entry] = {}  # per kind, the item that did not fit the last batch
        self.on_batch = on_batch
        self.queues: dict[str, asyncio.Queue[_Entry]] = {}
        self.arrived: dict[str, asyncio.Event] = {}
        self.tasks: list[asyncio.Task] = []
        self.running = 0  # batches on the model thread or waiting for it
        self.batch_seconds = 0.05  # running estimate of one batch's compute time, for Retry-After
        self.pending: set[asyncio.Future] = set()  # every submitted item's future until answered
        self.idle_trim_s = idle_trim_s  # 0: never trim
        self.busy_trim_s = busy_trim_s  # 0: never under load
        self.last_batch_end, self.trimmed = time.monotonic(), True
        self.last_trim = time.monotonic()
        # per kind, (the callers in the system when its last batch ended: answered and waiting, when)
        self.last_batch: dict[str, tuple[int, float]] = {}

    def start(self) -> None:
        for kind in KINDS:
            self.queues[kind] = asyncio.Queue(maxsize=self.queue_size)
            self.arrived[kind] = asyncio.Event()
            self.tasks.append(asyncio.get_running_loop().create_task(self._collect(kind), name=f"batch-{kind}"))
        if self.idle_trim_s > 0:
            self.tasks.append(asyncio.get_running_loop().create_task(self._trim_when_idle(), name="trim"))

    async def stop(self) -> None:
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        await asyncio.to_thread(self.model.shutdown)  # the loop answers meanwhile

    def load(self, warmup: bool) -> concurrent.futures.Future:
        return self.model.load(warmup)

    def depth(self, kind: str) -> int:
        return self.queues[kind].qsize()

    def refusal(self, kind: str) -> QueueFull | None:
        """The refusal a new item of this kind would get now (the queue is full), or None: the
        middleware asks before a body is even read."""
        q = self.queues[kind]
        if not q.full():
            return None
        waits = (q.qsize() / self.max_batch_size + 1) * self.batch_seconds
        return QueueFull(kind, max(1.0, waits))

    async def submit(self, item: WorkItem):
        """Queue one item and wait for its result; raises QueueFull or DeadlineExceeded."""
        q = self.queues[item.kind]
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        if (refused := self.refusal(item.kind)) is not None:
            raise refused
        q.put_nowait(_Entry(item, fut))
        self.arrived[item.kind].set()
        self.pending.add(fut)
        try:
            return await fut
        finally:
            self.pending.discard(fut)

    def abort(self, exc: Exception) -> None:
        """Answer every item not yet answered with ``exc`` (queued or running: a running batch's
        results are then dropped)."""
        for fut in list(self.pending):
            if not fut.done():
                fut.set_exception(exc)

    def _coming_back(self, kind: str, collected: int) -> bool:
        """Whether more callers are likely on their way although the model is idle: fewer items are
        collected than there were callers when the last batch of this kind ended (its own, just
        answered, and those waiting behind it), and it ended within ``max_wait_ms`` (or one batch's
        compute time, if longer), as a closed loop's callers come back one after another once their
        answers went out. Without this wait the first caller back starts a batch of one and the
        others the next (measured at concurrency 32: batches of 1 and 31 in turn); counting only the
        last batch's own callers, two halves of a closed loop leapfrog for good (measured at
        concurrency 8: batches of 4.0 on average, 7.9 with them counted)."""
        size, ended = self.last_batch.get(kind, (0, 0.0))
        window = max(self.max_wait_s, self.batch_seconds)
        return collected < size and time.monotonic() - ended < window

    def _return_wait(self) -> float:
        """How long an idle model waits for callers coming back: ``max_wait_ms``, or a share of one
        batch's compute time if longer. Their answers are encoded and sent, and their next requests
        read, after the batch ends; that takes longer than 5 ms for a few callers, and a batch of
        half the callers costs nearly as much as one of all of them."""
        return max(self.max_wait_s, RETURN_WAIT_SHARE * self.batch_seconds)

    def idle(self) -> bool:
        return self.running == 0 and not self.held and all(q.empty() for q in self.queues.values())

    async def _trim_when_idle(self) -> None:
        while True:
            await asyncio.sleep(self.idle_trim_s / 4)
            if not self.trimmed and self.idle() and time.monotonic() - self.last_batch_end >= self.idle_trim_s:
                self.trimmed, self.last_trim = True, time.monotonic()
                await asyncio.wrap_future(self.model.trim())

    async def _collect(self, kind: str) -> None:
        q = self.queues[kind]
        while True:
            first = self.held.pop(kind, None) or await q.get()
            batch, rows = [first], first.item.rows
            start = time.monotonic()
            while len(batch) < self.max_batch_size:
                try:
                    e = q.get_nowait()
                except asyncio.QueueEmpty:
                    e = None
                if e is not None:
                    if rows + e.item.rows > self.max_batch_rows:  # it starts the next batch
                        self.held[kind] = e
                        break
                    batch.append(e)
                    rows += e.item.rows
                    continue
                if self.running == 0 and not self._coming_back(kind, len(batch)):
                    break  # an idle model and nobody expected: waiting would only add latency
                left = start + (self.max_wait_s if self.running else self._return_wait()) - time.monotonic()
                if left <= 0:
                    break
                # wait on an event, not on q.get(): a cancelled get could drop an item
                self.arrived[kind].clear()
                try:
                    await asyncio.wait_for(self.arrived[kind].wait(), left)
                except TimeoutError:
                    break
            now = time.monotonic()
            live = []
            for e in batch:
                if e.future.done():  # the caller went away
                    continue
                if now > e.item.deadline:
                    e.future.set_exception(DeadlineExceeded())
                    continue
                live.append(e)
            if not live:
                continue
            started = time.monotonic()
            self.running += 1
            answered = _all_answered(live)
            try:
                running = self.model.run(PRIORITY[kind], kind, [e.item for e in live], answered)
                for e in live:
                    e.future.add_done_callback(lambda _, r=running, a=answered: self.model.notify(r, a))
                results = await asyncio.wrap_future(running)
            except Exception as exc:  # noqa: BLE001 - every caller of the batch gets the error
                results = [exc] * len(live)
            finally:
                self.running -= 1
                self.last_batch_end, self.trimmed = time.monotonic(), False
            compute = time.monotonic() - started
            if self.busy_trim_s > 0 and self.last_batch_end - self.last_trim >= self.busy_trim_s:
                self.last_trim = self.last_batch_end
                self.model.trim()  # before the next batch; nobody waits on it
            waiting = q.qsize() + (kind in self.held)
            self.last_batch[kind] = (len(live) + waiting, self.last_batch_end)
            self.batch_seconds = 0.8 * self.batch_seconds + 0.2 * compute
            for e, r in zip(live, results, strict=True):
                if e.future.done():
                    continue
                if isinstance(r, Exception):
                    e.future.set_exception(r)
                else:
                    e.future.set_result((r, started - e.item.enqueued, compute))
            if self.on_batch is not None:
                self.on_batch(kind, len(live), compute, [started - e.item.enqueued for e in live])
