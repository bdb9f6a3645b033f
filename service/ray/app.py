"""The service on Ray Serve: the same app (``service.app.create_app``: routes, schemas, errors,
request ids, Server-Timing, auth, metrics) as an ingress deployment, and the model as a deployment
of N replicas, each loading the checkpoint once (memory-mapped) and batching with ``@serve.batch``
(max batch size and wait from the same settings as ``dwam serve``).

    dwam serve --ray --replicas 2                     # a local Ray instance on 127.0.0.1
    serve run deploy/ray/serve_config.yaml            # against a running cluster

The ingress reads the checkpoint's description alone (``ModelRunner.load_spec``: config,
tokenizers, decision vocabulary, card; no weights): it checks inputs and writes the answers, as the
single-process service does; the replicas run the model. A request sent to a replica that dies is
sent again (the work is deterministic for its seed), so a killed replica loses nothing accepted.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from dataclasses import dataclass
from typing import Any

import torch
from ray import serve
from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError
from ray.serve.exceptions import BackPressureError
from ray.serve.handle import DeploymentHandle

from ..app import create_app
from ..batcher import DeadlineExceeded, QueueFull
from ..runner import ModelRunner
from ..settings import Settings
from ..state import ServiceState
from ..work import KINDS, Work, WorkItem

log = logging.getLogger("dwam.ray")

APP_NAME = "dwam"
RETRIES = 3  # sends of one item after its replica died
REPLICA_GONE = (ActorDiedError, ActorUnavailableError, RayActorError)


@dataclass
class RemoteItem:
    """One scene's work as sent to a replica, with a wall-clock deadline (monotonic clocks are
    per machine)."""

    work: Work
    deadline_unix: float


@dataclass
class RemoteResult:
    value: Any  # the engine's result, or the exception meant for this item
    queue_s: float
    compute_s: float
    batch_size: int
    first: bool  # the first item of its batch: the one that reports the batch's metrics


class ModelReplica:
    """A model replica: one ``ModelRunner``, one model thread, a ``@serve.batch`` queue per kind."""

    def __init__(self, settings: dict, threads: int) -> None:
        s = Settings(**settings)
        torch.set_num_threads(threads)
        self.runner = ModelRunner(str(s.checkpoint), s.device, s.dtype, s.max_pass_rows)
        self.runner.load()
        if s.warmup:
            self.runner.warmup()
        self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="dwam-model")
        size, wait = (s.max_batch_size, s.max_wait_ms / 1e3) if s.batching else (1, 0.0)
        for kind in KINDS:
            batched = getattr(self, f"_{kind}")
            batched.set_max_batch_size(size)
            batched.set_batch_wait_timeout_s(wait)

    async def plan(self, item: RemoteItem) -> RemoteResult:
        return await self._plan(item)

    async def imagine(self, item: RemoteItem) -> RemoteResult:
        return await self._imagine(item)

    async def surprise(self, item: RemoteItem) -> RemoteResult:
        return await self._surprise(item)

    @serve.batch(max_batch_size=16, batch_wait_timeout_s=0.005)
    async def _plan(self, items: list[RemoteItem]) -> list[RemoteResult]:
        return await self._run("plan", items)

    @serve.batch(max_batch_size=16, batch_wait_timeout_s=0.005)
    async def _imagine(self, items: list[RemoteItem]) -> list[RemoteResult]:
        return await self._run("imagine", items)

    @serve.batch(max_batch_size=16, batch_wait_timeout_s=0.005)
    async def _surprise(self, items: list[RemoteItem]) -> list[RemoteResult]:
        return await self._run("surprise", items)

    async def _run(self, kind: str, items: list[RemoteItem]) -> list[RemoteResult]:
        now = time.time()
        live = [i for i, it in enumerate(items) if it.deadline_unix > now]
        out: list[RemoteResult] = [RemoteResult(DeadlineExceeded(), 0.0, 0.0, 0, False) for _ in items]
        if not live:
            return out
        work = [WorkItem(items[i].work) for i in live]
        started = time.monotonic()
        try:
            loop = asyncio.get_running_loop()
            results = await loop.run_in_executor(self.executor, self.runner.run, kind, work)
        except Exception as exc:  # noqa: BLE001 - every item of the batch gets the error
            results = [exc] * len(live)
        compute = time.monotonic() - started
        for k, (i, r) in enumerate(zip(live, results, strict=True)):
            out[i] = RemoteResult(r, 0.0, compute, len(live), k == 0)
        return out


class RemoteBatcher:
    """The ``Batcher``'s interface for ``create_app``, over the model deployment's handle: the
    batching happens in the replicas. Ray Serve's ``max_queued_requests`` refuses at once when
    full (429 here), a replica that died has the item sent again."""

    def __init__(self, handle: DeploymentHandle, state: ServiceState) -> None:
        self.handle, self.state = handle, state
        # reads this process's model description (checks and answers), off the event loop
        self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="dwam-load")
        self.waiting = dict.fromkeys(KINDS, 0)

    def start(self) -> None:
        pass

    def load(self, warmup: bool) -> concurrent.futures.Future:
        """This process's model description, for the checks and the answers: no weights (the
        replicas load and warm up their own)."""
        return self.executor.submit(self.state.runner.load_spec)

    async def stop(self) -> None:
        self.executor.shutdown(wait=False)

    def depth(self, kind: str) -> int:
        return self.waiting[kind]

    def refusal(self, kind: str) -> QueueFull | None:
        return None  # the replicas' queues refuse (max_queued_requests)

    def abort(self, exc: Exception) -> None:
        pass  # Ray Serve drains its replicas itself (graceful_shutdown_timeout_s)

    async def submit(self, item: WorkItem):
        left = item.deadline - time.monotonic()
        if left <= 0:
            raise DeadlineExceeded()
        remote = RemoteItem(item.work, time.time() + left)
        sent = time.monotonic()
        self.waiting[item.kind] += 1
        try:
            for attempt in range(RETRIES + 1):
                response = getattr(self.handle, item.kind).remote(remote)
                try:
                    r: RemoteResult = await response
                    break
                except BackPressureError:
                    raise QueueFull(item.kind, 1.0) from None
                except REPLICA_GONE:
                    if attempt == RETRIES:
                        raise
                    log.warning("a replica went away; sending the %s again", item.kind)
                except asyncio.CancelledError:
                    response.cancel()
                    raise
        finally:
            self.waiting[item.kind] -= 1
        if isinstance(r.value, Exception):
            raise r.value
        queue = max(0.0, time.monotonic() - sent - r.compute_s)
        if r.first:
            self.state.metrics.observe_batch(item.kind, r.batch_size, r.compute_s, [queue])
        else:
            self.state.metrics.queue_seconds.labels(item.kind).observe(queue)
        return r.value, queue, r.compute_s


@serve.ingress()
class Ingress:
    """The HTTP app: ``create_app`` with the model deployment behind it."""

    def __init__(self, model: DeploymentHandle, settings: dict) -> None:
        # the ingress only checks inputs and writes answers: no weights, no warm-up run
        self.model, self.settings = model, Settings(**{**settings, "warmup": False})

    def __serve_build_asgi_app__(self):
        return create_app(
            self.settings, batcher=lambda state: RemoteBatcher(self.model, state), proxy_sets_request_id=True
        )


def build_app(settings: Settings, replicas: int = 1, threads_per_replica: int | None = None):
    """The Serve application: the ingress and ``replicas`` model replicas, ``threads_per_replica``
    torch threads each (default: the machine's cores shared out, at least 1)."""
    threads = threads_per_replica or max(1, (torch.get_num_threads() or 1) // replicas)
    values = settings.model_dump(mode="json", exclude={"api_key"})
    if settings.api_key is not None:
        values["api_key"] = settings.api_key.get_secret_value()
    model = serve.deployment(ModelReplica).options(
        name="Model",
        num_replicas=replicas,
        max_ongoing_requests=max(2 * settings.max_batch_size, 8),
        max_queued_requests=settings.queue_size,
        ray_actor_options={"num_cpus": 0},
        health_check_period_s=2,
        graceful_shutdown_timeout_s=settings.drain_grace_s,
    )
    ingress = serve.deployment(Ingress).options(
        name="Ingress", max_ongoing_requests=settings.max_connections, ray_actor_options={"num_cpus": 0}
    )
    return ingress.bind(model.bind(values, threads), values)


def app_builder(args: dict):
    """For ``serve run`` and ``serve_config.yaml``: ``args`` are the settings (as for ``dwam
    serve``: checkpoint, max_batch_size, ...) plus ``replicas`` and ``threads_per_replica``."""
    args = dict(args)
    replicas = int(args.pop("replicas", 1))
    threads = args.pop("threads_per_replica", None)
    return build_app(Settings(**args), replicas, int(threads) if threads else None)
