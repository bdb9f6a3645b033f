"""The batcher and the model thread: how requests become batches (closed-loop callers coming
back together, rows bounded, the most urgent first), and when free memory goes back."""

import asyncio
import concurrent.futures
import threading
import time

import httpx
import pytest

from model_core import EditOptions, LateralShift, ModelConfig, PlanOptions, Scene
from service import batcher as batcher_module
from service.calls.plan import PlanWork
from service.calls.surprise import SurpriseWork
from service.model_thread import ModelThread
from service.runner import ModelRunner
from service.work import WorkItem

from .conftest import scene_body, start_server

CFG = ModelConfig.from_name("test")


def test_free_memory_goes_back_when_idle_not_under_load(monkeypatch):
    """The heap is trimmed once the model has been idle for idle_trim_s after a batch: never while
    batches keep coming closer together than that, once after the last, not again while idle."""
    calls = []
    monkeypatch.setattr(batcher_module, "release_memory", lambda: calls.append(time.monotonic()) or True)

    class Stub:
        def run(self, kind, items, cancelled=None):
            time.sleep(0.02)
            return [None] * len(items)

    async def main():
        b = batcher_module.Batcher(Stub(), max_batch_size=4, max_wait_ms=0, queue_size=8, idle_trim_s=0.4)
        b.start()
        for _ in range(10):  # a batch every 0.1 s
            await b.submit(WorkItem(PlanWork(Scene(velocity=(1.0, 0.0)), PlanOptions())))
            await asyncio.sleep(0.08)
        during = len(calls)
        await asyncio.sleep(1.2)
        after = len(calls)
        await b.stop()
        return during, after

    assert asyncio.run(main()) == (0, 1)


def test_free_memory_goes_back_under_load_every_busy_trim_s(monkeypatch):
    """Batches that never leave the model idle for idle_trim_s: the heap is trimmed between them
    every busy_trim_s (0.3 s; a trim waits for the end of a batch, so a little later), on the
    model thread."""
    calls = []
    monkeypatch.setattr(batcher_module, "release_memory", lambda: calls.append(threading.current_thread()) or True)

    class Stub:
        def run(self, kind, items, cancelled=None):
            time.sleep(0.02)
            return [threading.current_thread()] * len(items)

    async def main():
        b = batcher_module.Batcher(
            Stub(), max_batch_size=4, max_wait_ms=0, queue_size=8, idle_trim_s=5.0, busy_trim_s=0.3
        )
        b.start()
        start, model_threads = time.monotonic(), set()
        for _ in range(40):  # a batch every 0.03 s
            result, _, _ = await b.submit(WorkItem(PlanWork(Scene(velocity=(1.0, 0.0)), PlanOptions())))
            model_threads.add(result)
            await asyncio.sleep(0.01)
        span = time.monotonic() - start
        await b.stop()
        return span, model_threads

    span, model_threads = asyncio.run(main())
    assert 2 <= int(span / 0.4) <= len(calls) <= int(span / 0.3), (span, len(calls))
    assert set(calls) == model_threads


class SizeRecorder:
    """A model runner that takes ``seconds`` per batch and records each batch's size."""

    def __init__(self, seconds: float) -> None:
        self.seconds, self.sizes = seconds, []

    def run(self, kind, items, cancelled=None):
        self.sizes.append(len(items))
        time.sleep(self.seconds)
        return [None] * len(items)


def test_a_closed_loops_callers_coming_back_are_batched_together():
    """Four callers, each sending again a few ms after its answer (a closed loop): with the model
    idle, the first back waits for the others (the last batch held four), so the batches hold all
    four, not one and then three; a caller after a pause longer than max_wait_ms starts at once."""
    stub = SizeRecorder(0.02)
    sizes = stub.sizes

    async def main():
        b = batcher_module.Batcher(stub, max_batch_size=8, max_wait_ms=30, queue_size=16)
        b.start()
        scene = Scene(velocity=(1.0, 0.0))

        async def caller(k: int):
            for _ in range(6):
                await b.submit(WorkItem(PlanWork(scene, PlanOptions())))
                await asyncio.sleep(0.003 * k)

        await asyncio.gather(*(caller(k) for k in range(4)))
        await asyncio.sleep(0.1)
        t = time.monotonic()
        await b.submit(WorkItem(PlanWork(scene, PlanOptions())))
        lone = time.monotonic() - t
        await b.stop()
        return lone

    lone = asyncio.run(main())
    assert sizes[-1] == 1 and lone < 0.02 + 0.015, (sizes, lone)
    assert sizes[-4:-1] == [4, 4, 4] and sum(sizes[:-1]) == 24, sizes


def test_two_halves_of_a_closed_loop_merge_into_one_batch():
    """Eight callers, four of them starting while the first four's batch runs, each sending again
    10 ms after its answer (longer than max_wait_ms, shorter than a quarter of a batch): the idle
    model waits for the last batch's callers besides those already waiting, so the halves merge
    into batches of eight instead of leapfrogging as batches of four for good."""
    stub = SizeRecorder(0.1)
    sizes = stub.sizes

    async def main():
        b = batcher_module.Batcher(stub, max_batch_size=16, max_wait_ms=2, queue_size=16)
        b.start()
        scene = Scene(velocity=(1.0, 0.0))

        async def caller(k: int):
            await asyncio.sleep(0.05 * (k // 4))
            for _ in range(5):
                await b.submit(WorkItem(PlanWork(scene, PlanOptions())))
                await asyncio.sleep(0.01)

        await asyncio.gather(*(caller(k) for k in range(8)))
        await b.stop()

    asyncio.run(main())
    assert sizes[0] == 4 and sum(sizes) == 40, sizes
    assert sizes[1:4] == [8, 8, 8], sizes


def test_the_model_thread_runs_the_most_urgent_first():
    """Waiting tasks run by priority, then arrival; run_waiting is only for the model thread."""
    t = ModelThread()
    gate, order = threading.Event(), []
    try:
        first = t.submit_at(5, gate.wait)
        futures = [t.submit_at(p, order.append, name) for p, name in ((3, "c"), (1, "a"), (2, "b"), (1, "a2"))]
        gate.set()
        first.result(5)
        for f in futures:
            f.result(5)
        assert order == ["a", "a2", "b", "c"]
        with pytest.raises(RuntimeError, match="model thread"):
            t.run_waiting(9)
    finally:
        t.shutdown()


def test_plans_run_between_the_passes_of_a_heavy_batch():
    """A plan that arrives while a surprise runs is answered at the surprise's next pass, not
    after all of it: the engine's question between passes lets the more urgent batches run."""
    order: list[str] = []

    class Stub:
        def run(self, kind, items, cancelled=None):
            if kind == "surprise":
                for k in range(10):
                    time.sleep(0.05)
                    order.append(f"pass {k}")
                    cancelled()
            else:
                order.append("plan")
            return [None] * len(items)

    async def main():
        b = batcher_module.Batcher(Stub(), max_batch_size=4, max_wait_ms=0, queue_size=8)
        b.start()
        scene = Scene(velocity=(1.0, 0.0))
        heavy = asyncio.create_task(
            b.submit(WorkItem(SurpriseWork(scene, None, [LateralShift(1.0)], EditOptions(), False)))
        )
        await asyncio.sleep(0.12)
        await b.submit(WorkItem(PlanWork(scene, PlanOptions())))
        await heavy
        await b.stop()

    asyncio.run(main())
    assert order.count("plan") == 1 and order.index("plan") <= 4, order


class RecordingRunner(ModelRunner):
    """The real runner, recording each batch's rows; each batch takes at least 0.2 s."""

    batches: list = []

    def run(self, kind, items, cancelled=None):
        self.batches.append([it.rows for it in items])
        time.sleep(0.2)
        return super().run(kind, items, cancelled)


def test_batches_are_bounded_by_rows(checkpoint):
    """max_batch_rows bounds the model sequences of a batch: plans of 8 samples go two at a time
    under a budget of 16 rows, and every one is answered."""
    RecordingRunner.batches = []
    srv = start_server(
        checkpoint,
        RecordingRunner,
        warmup=False,
        max_batch_size=8,
        max_batch_rows=16,
        max_counterfactuals=8,
        max_wait_ms=50,
    )
    try:
        body = {"scenes": [scene_body(CFG, k) for k in range(4)], "options": {"n_samples": 8}}
        with concurrent.futures.ThreadPoolExecutor(2) as ex:
            answers = list(ex.map(lambda _: httpx.post(srv.url + "/v1/plan", json=body, timeout=60), range(2)))
        assert [a.status_code for a in answers] == [200, 200]
        assert all(len(r["samples"]) == 8 for a in answers for r in a.json()["results"])
        sizes = [sum(b) for b in RecordingRunner.batches]
        assert sum(sizes) == 2 * 4 * 8 and max(sizes) <= 16 and max(len(b) for b in RecordingRunner.batches) == 2
    finally:
        srv.stop()
