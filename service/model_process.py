"""The model in a worker process of its own (``Settings.model_process``), fed over a pipe.

The serving process then runs HTTP, checks, batching and the answers' encoding on its own GIL,
and the worker runs the model, at a lower OS priority (``Settings.model_nice``): when a request
arrives the kernel gives the event loop a core at once, where in one process a model thread that
holds the GIL keeps the loop waiting however it is prioritised (``model_thread``'s note). The
worker keeps ``ModelThread``'s order: its receiving thread queues each batch by priority, and a
running batch yields to more urgent ones between its editing rounds and passes.

Messages to the worker: ``("load", id, warmup)``, ``("run", id, priority, kind, items)``,
``("cancel", id)`` (every caller of that batch has its answer: it stops at its next round),
``("trim", id)``, ``("stop",)``; back: ``(id, ok, result or exception)``. If the worker dies, what
it was running or holding is answered ``ModelLost`` (a 503 with Retry-After), and a new worker
is started and loaded (``on_state`` reports it unready, then ready).
"""

from __future__ import annotations

import concurrent.futures
import itertools
import logging
import multiprocessing
import multiprocessing.reduction
import os
import queue
import threading
from collections.abc import Callable
from multiprocessing.connection import Connection

from model_core import InputError
from model_core.runtime import release_memory

from .model_thread import ModelThread
from .runner import ModelRunner

log = logging.getLogger("dwam.model_process")


class ModelLost(Exception):
    """The model's worker process exited while this work was queued or running."""


# the engine's input errors cross the pipe whole (field and message), as 422s name their field
multiprocessing.reduction.register(InputError, lambda e: (InputError, (e.field, e.message)))


def _loaded(runner: ModelRunner, warmup: bool) -> None:
    runner.load()
    if warmup:
        runner.warmup()


def _worker(conn: Connection, runner: ModelRunner, nice: int) -> None:
    """The worker's main thread: receive, queue on the model thread, answer as work ends."""
    if nice:
        os.nice(nice)  # this thread's priority, inherited by the model thread and its OpenMP team
    model = ModelThread()
    queued: set[int] = set()  # tasks not yet answered
    cancelled: set[int] = set()  # of those, the ones whose callers all have their answer
    send_lock = threading.Lock()

    def reply(task: int, fut: concurrent.futures.Future) -> None:
        with send_lock:
            queued.discard(task)
            cancelled.discard(task)
        try:
            out = (task, True, fut.result())
        except BaseException as e:  # noqa: BLE001 - the serving process raises it for the caller
            out = (task, False, e)
        with send_lock:
            try:
                conn.send(out)
            except Exception as e:  # noqa: BLE001 - an unpicklable result or error: say what it was
                conn.send((task, False, RuntimeError(f"{type(e).__name__} sending a result: {e}")))

    def between_of(task: int, priority: int) -> Callable[[], bool]:
        def between() -> bool:
            model.run_waiting(priority)
            return task in cancelled

        return between

    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break  # the serving process is gone
        op = msg[0]
        if op == "stop":
            break
        if op == "cancel":
            with send_lock:
                if msg[1] in queued:  # not one answered meanwhile
                    cancelled.add(msg[1])
            continue
        task = msg[1]
        with send_lock:
            queued.add(task)
        if op == "run":
            _, _, priority, kind, items = msg
            fut = model.submit_at(priority, runner.run, kind, items, between_of(task, priority))
        elif op == "load":
            fut = model.submit(_loaded, runner, msg[2])
        else:  # "trim"
            fut = model.submit(release_memory)
        fut.add_done_callback(lambda f, t=task: reply(t, f))
    model.shutdown(wait=True, cancel_futures=True)


class _Task(concurrent.futures.Future):
    """A message's answer, with its id (``cancel`` names the batch by it)."""

    def __init__(self, task: int) -> None:
        super().__init__()
        self.task = task


class ModelProcess:
    """The ``Batcher``'s model (``run``, ``load``, ``trim``, ``shutdown``) in a worker process.

    Messages go out on a sender thread (pickling a batch of decoded frames and writing it to the
    pipe never holds up the event loop) and answers come back on a reader thread."""

    def __init__(self, runner: ModelRunner, nice: int = 0, on_state: Callable[[bool], None] | None = None) -> None:
        self.runner, self.nice, self.on_state = runner, nice, on_state
        self._ids = itertools.count()
        self._pending: dict[int, concurrent.futures.Future] = {}
        self._lock = threading.Lock()
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._warmup = False
        self._loaded = False  # a worker that dies before its first load is not replaced (a bad checkpoint)
        self._stopping = False
        self._start()
        threading.Thread(target=self._write, name="dwam-model-sender", daemon=True).start()

    def _start(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process with threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker, args=(child, self.runner, self.nice), name="dwam-model", daemon=True)
        self._proc.start()
        child.close()
        threading.Thread(target=self._read, args=(self._conn,), name="dwam-model-reader", daemon=True).start()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def _send(self, msg: tuple) -> _Task:
        with self._lock:
            if self._stopping:
                raise RuntimeError("the model process is shut down")
            fut = _Task(next(self._ids))
            self._pending[fut.task] = fut
        self._outbox.put(((msg[0], fut.task, *msg[1:]), fut))
        return fut

    def _write(self) -> None:
        while True:
            msg, fut = self._outbox.get()
            if msg is None:
                return
            try:
                self._conn.send(msg)
            except Exception as e:  # noqa: BLE001 - a message not delivered fails its own caller
                if fut is None:
                    continue  # a cancel or the stop: the worker is gone already
                with self._lock:
                    self._pending.pop(fut.task, None)
                lost = isinstance(e, OSError)  # a closed or broken pipe: the worker died
                if not fut.done():
                    fut.set_exception(ModelLost("the model process is not running; retry") if lost else e)

    def load(self, warmup: bool) -> concurrent.futures.Future:
        """Load (and warm up) the worker's engine, and meanwhile on a thread this process's model
        description (``ModelRunner.load_spec``: the checks and the answers' encoding use its config,
        vocabularies and tokenizer; no weights)."""
        self._warmup = warmup
        remote = self._send(("load", warmup))
        done: concurrent.futures.Future = concurrent.futures.Future()

        def local() -> None:
            try:
                self.runner.load_spec()
                remote.result()
                self._loaded = True
                done.set_result(None)
            except BaseException as e:  # noqa: BLE001 - the caller's future carries it
                done.set_exception(e)

        threading.Thread(target=local, name="dwam-load", daemon=True).start()
        return done

    def run(self, priority: int, kind: str, items: list, answered: Callable[[], bool]) -> concurrent.futures.Future:
        """``runner.run`` of one batch in the worker, queued there by priority; ``answered`` is
        asked by ``notify`` as each of the batch's callers gets its answer."""
        return self._send(("run", priority, kind, items))

    def notify(self, fut: concurrent.futures.Future, answered: Callable[[], bool]) -> None:
        """One of ``fut``'s callers got its answer: cancel the batch if that was the last one."""
        if isinstance(fut, _Task) and not fut.done() and answered():
            self._outbox.put((("cancel", fut.task), None))

    def trim(self) -> concurrent.futures.Future:
        return self._send(("trim",))

    def shutdown(self) -> None:
        """Stop the worker (what it runs stops at its next round once its callers are answered)."""
        with self._lock:
            self._stopping = True
        self._outbox.put((("stop",), None))
        self._outbox.put((None, None))
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._conn.close()

    def _read(self, conn: Connection) -> None:
        while True:
            try:
                task, ok, value = conn.recv()
            except (EOFError, OSError):
                break
            except Exception as e:  # noqa: BLE001 - an answer that cannot be unpickled here
                log.exception("unreadable answer from the model process")
                value, ok, task = e, False, None
            with self._lock:
                fut = self._pending.pop(task, None)
            if fut is None:
                continue
            if ok:
                fut.set_result(value)
            else:
                fut.set_exception(value)
        self._lost(conn)

    def _lost(self, conn: Connection) -> None:
        """The worker's pipe closed: answer what it held and, unless shutting down or it never
        loaded, start another and load it."""
        with self._lock:
            pending, self._pending = self._pending, {}
            stopping = self._stopping
        for fut in pending.values():
            if not fut.done():
                fut.set_exception(ModelLost("the model process exited; retry"))
        if stopping or not self._loaded:
            return
        self._proc.join(timeout=5)
        log.error("the model process exited (code %s); starting another", self._proc.exitcode)
        if self.on_state is not None:
            self.on_state(False)
        conn.close()
        self._start()
        fut = self._send(("load", self._warmup))
        fut.add_done_callback(lambda f: self.on_state is not None and not f.exception() and self.on_state(True))
