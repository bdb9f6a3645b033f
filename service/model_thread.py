"""The one thread that runs the model, most urgent work first.

A ``concurrent.futures.Executor`` (so ``loop.run_in_executor`` takes it) over a priority queue:
tasks run in order of priority, then of arrival. A long task can yield: ``run_waiting(p)``, called
on the model thread from inside a task of priority ``p`` (between its editing rounds or passes),
runs every waiting task more urgent than ``p`` there and then, so light plans queued behind a
heavy surprise wait one pass of it, not all of it.

All of the model's torch work runs here (the request checks on other threads stay below torch's
parallel grain size): a second thread running torch's parallel kernels starts
a second OpenMP team, and on two cores this thread's kernels then take about a third longer. Python's
GIL interval is left at its 5 ms: at 0.5 ms a burst of heavy surprises took over three times as long.
Nor do the model's threads run at a lower OS priority: at nice 10 a plan refused with a full queue
got its 429 later (p99 45 ms against 18 at the client), as a model thread descheduled while holding
the GIL keeps the event loop waiting. Nor do its OpenMP workers sleep at once between kernels
(``OMP_WAIT_POLICY=PASSIVE``): the 429's p99 halved (14 against 30 ms at the client, medians of
three runs), but a plan at batch 1 took twice as long (83 against 40 ms) and batch 32 a third
longer; shorter spins (``GOMP_SPINCOUNT`` 5000-20000) cost 7-30% at batch 1.
"""

from __future__ import annotations

import concurrent.futures
import heapq
import itertools
import threading


class ModelThread(concurrent.futures.Executor):
    def __init__(self, name: str = "dwam-model") -> None:
        self._heap: list = []
        self._cv = threading.Condition()
        self._seq = itertools.count()
        self._shutdown = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn, /, *args, **kwargs) -> concurrent.futures.Future:
        """The most urgent priority (0): loading, warm-up, upkeep."""
        return self.submit_at(0, fn, *args, **kwargs)

    def submit_at(self, priority: int, fn, /, *args, **kwargs) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._cv:
            if self._shutdown:
                raise RuntimeError("the model thread is shut down")
            heapq.heappush(self._heap, (priority, next(self._seq), fut, fn, args, kwargs))
            self._cv.notify()
        return fut

    def run_waiting(self, priority: int) -> int:
        """On the model thread, inside a task of ``priority``: run the waiting tasks more urgent
        than it (a smaller number). Returns how many ran."""
        if threading.current_thread() is not self._thread:
            raise RuntimeError("run_waiting is for the model thread")
        ran = 0
        while True:
            with self._cv:
                if not self._heap or self._heap[0][0] >= priority:
                    return ran
                task = heapq.heappop(self._heap)
            _execute(task)
            ran += 1

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._cv:
            self._shutdown = True
            if cancel_futures:
                for task in self._heap:
                    task[2].cancel()
                self._heap.clear()
            self._cv.notify_all()
        if wait:
            self._thread.join()

    def _loop(self) -> None:
        while True:
            with self._cv:
                while not self._heap and not self._shutdown:
                    self._cv.wait()
                if not self._heap:
                    return  # shut down, nothing left
                task = heapq.heappop(self._heap)
            _execute(task)


def _execute(task) -> None:
    _, _, fut, fn, args, kwargs = task
    if not fut.set_running_or_notify_cancel():
        return
    try:
        fut.set_result(fn(*args, **kwargs))
    except BaseException as e:  # noqa: BLE001 - handed to whoever waits on the future
        fut.set_exception(e)
