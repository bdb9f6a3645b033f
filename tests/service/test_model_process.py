"""The model in a worker process (``Settings.model_process``): the same answers as in one process,
a lower OS priority, cancellation across the pipe, input errors whole, and a worker that dies
replaced."""

import asyncio
import multiprocessing
import os
import time

import httpx
import pytest

from model_core import InputError, ModelConfig, PlanOptions, Scene
from model_core.calls import Abandoned
from service.batcher import Batcher
from service.calls.plan import PlanWork
from service.model_process import ModelLost, ModelProcess
from service.runner import ModelRunner
from service.work import WorkItem

from .conftest import scene_body, start_server, weights_metric

CFG = ModelConfig.from_name("test")


class ScriptedRunner(ModelRunner):
    """No model: a plan's ``rounds`` says what its batch does in the worker. 1: answer the worker's
    pid at once; 2: poll ``cancelled`` every 10 ms for up to 20 s (then answer); 3: the worker
    dies; 4: an input error."""

    def load(self):
        return None

    def load_spec(self):
        return None

    def warmup(self):
        pass

    def run(self, kind, items, cancelled=None):
        rounds = items[0].work.options.rounds
        if rounds == 2:
            end = time.monotonic() + 20
            while time.monotonic() < end:
                if cancelled is not None and cancelled():
                    raise Abandoned()
                time.sleep(0.01)
        elif rounds == 3:
            os._exit(3)
        elif rounds == 4:
            raise InputError("scenes[0].frame_tokens", "not a token id")
        return [os.getpid()] * len(items)


def _item(rounds: int) -> WorkItem:
    return WorkItem(PlanWork(Scene(velocity=(1.0, 0.0)), PlanOptions(rounds=rounds)))


def test_a_server_with_the_model_in_a_worker_process_answers_as_one_without(checkpoint):
    """Plans and imagined futures equal the in-process server's; the model runs in a process of
    its own at ``model_nice`` below the server's priority, which is gone once the server stops;
    the server's own process holds no weights (it checks and answers by the model's description)."""
    split = start_server(checkpoint, model_process=True)
    local = start_server(checkpoint)
    try:
        worker = split.app.state.svc.batcher.model
        assert worker.pid != os.getpid()
        assert os.getpriority(os.PRIO_PROCESS, worker.pid) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 10)
        for route, body in (
            ("/v1/plan", {"scenes": [scene_body(CFG, 1), scene_body(CFG, 2)], "options": {"rounds": 3}}),
            ("/v1/imagine", {"scene": scene_body(CFG, 3), "return_tokens": True}),
        ):
            a = httpx.post(split.url + route, json=body, timeout=60)
            b = httpx.post(local.url + route, json=body, timeout=60)
            assert a.status_code == b.status_code == 200, (a.text, b.text)
            assert {k: v for k, v in a.json().items() if k != "timings"} == {
                k: v for k, v in b.json().items() if k != "timings"
            }
        assert split.app.state.svc.runner.engine is None and local.app.state.svc.runner.engine is not None
        assert weights_metric(httpx.get(split.url + "/metrics").text) == 0
        assert weights_metric(httpx.get(local.url + "/metrics").text) > 1e5
    finally:
        split.stop()
        local.stop()
    assert not worker._proc.is_alive()


def test_a_batch_whose_callers_left_stops_in_the_worker_and_input_errors_cross_whole():
    """A caller that goes away cancels its batch at the worker's next round: the model is free for
    the next item at once, not after the 20 s the batch would take. A ValueError naming its field
    arrives as that error."""

    async def main():
        runner = ScriptedRunner("unused")
        b = Batcher(runner, max_batch_size=4, max_wait_ms=0, queue_size=8, model=ModelProcess(runner))
        b.start()
        try:
            await asyncio.wrap_future(b.load(False))
            slow = asyncio.create_task(b.submit(_item(2)))
            await asyncio.sleep(0.5)
            slow.cancel()
            t = time.monotonic()
            (pid, _, _) = await asyncio.wait_for(b.submit(_item(1)), 5)
            freed = time.monotonic() - t
            with pytest.raises(InputError) as err:
                await b.submit(_item(4))
            return pid, freed, err.value.field
        finally:
            await b.stop()

    pid, freed, field = asyncio.run(main())
    assert pid != os.getpid()
    assert freed < 2.0, freed
    assert field == "scenes[0].frame_tokens"


def test_a_worker_that_dies_is_answered_and_replaced():
    """The work it held is answered ``ModelLost`` (a 503 with Retry-After); the service reports
    itself unready, starts a new worker, loads it, is ready again, and the next item runs there."""
    states = []

    async def main():
        runner = ScriptedRunner("unused")
        model = ModelProcess(runner, on_state=states.append)
        b = Batcher(runner, max_batch_size=4, max_wait_ms=0, queue_size=8, model=model)
        b.start()
        try:
            await asyncio.wrap_future(b.load(False))
            (first, _, _) = await b.submit(_item(1))
            with pytest.raises(ModelLost):
                await b.submit(_item(3))
            deadline = time.monotonic() + 60
            while states != [False, True]:
                assert time.monotonic() < deadline, states
                await asyncio.sleep(0.05)
            (second, _, _) = await b.submit(_item(1))
            return first, second
        finally:
            await b.stop()

    first, second = asyncio.run(main())
    assert first != second and os.getpid() not in (first, second)


class DiesLoadingRunner(ScriptedRunner):
    """A worker that exits while it loads (a checkpoint it cannot read, say)."""

    def load(self):
        if multiprocessing.parent_process() is not None:  # in the worker
            os._exit(4)


def test_a_worker_that_dies_loading_fails_the_load_and_is_not_started_again():
    """The load is answered ``ModelLost`` (the server reports a failed load) and no new worker is
    started over and over."""
    model = ModelProcess(DiesLoadingRunner("unused"))
    try:
        with pytest.raises(ModelLost):
            model.load(False).result(timeout=60)
        pid = model.pid
        time.sleep(1.0)
        assert model.pid == pid and not model._proc.is_alive()
    finally:
        model.shutdown()
