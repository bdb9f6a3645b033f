"""``create_app()``: the FastAPI application around a ``ModelRunner`` and a ``Batcher``: its state
(``state``), routes (``routes``), error answers (``errors``) and middleware (``middleware``)."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

from model_core.checkpoint import read_config

from .auth import DOCS_ASSETS
from .batcher import Batcher
from .errors import register_errors
from .metrics import Metrics
from .middleware import ServiceMiddleware
from .model_process import ModelProcess
from .openapi import install_openapi
from .routes import router
from .runner import ModelRunner
from .settings import Settings
from .state import ServiceState
from .work import KINDS

log = logging.getLogger("dwam.service")


def local_batcher(state: ServiceState) -> Batcher:
    """Batches collected on the loop, run on one model thread: in this process, or with
    ``model_process`` in a worker process at ``model_nice``."""
    s = state.settings

    def model_state(ready: bool) -> None:  # a worker that died is replaced: unready until reloaded
        state.ready = ready

    model = ModelProcess(state.runner, s.model_nice, model_state) if s.model_process else None
    return Batcher(
        state.runner,
        max_batch_size=s.max_batch_size if s.batching else 1,
        max_wait_ms=s.max_wait_ms if s.batching else 0.0,
        queue_size=s.queue_size,
        on_batch=state.metrics.observe_batch,
        max_batch_rows=s.max_batch_rows,
        idle_trim_s=s.idle_trim_s,
        busy_trim_s=s.busy_trim_s,
        model=model,
    )


def create_app(
    settings: Settings | None = None,
    runner: ModelRunner | None = None,
    batcher: Callable[[ServiceState], Any] = local_batcher,
    proxy_sets_request_id: bool = False,
) -> FastAPI:
    """The service. ``batcher(state)`` makes what runs the model's work (``submit``, ``depth``,
    ``refusal``, ``start``, ``stop``, ``load``): by default ``local_batcher``; ``service.ray`` passes one
    that sends the work to Ray Serve replicas. The runner loads this process's engine (used to
    check inputs and encode answers; with the local batcher it also runs the model). Behind a
    proxy that answers with ``X-Request-Id`` itself (Ray Serve's, which hands the app the client's
    id or its own) ``proxy_sets_request_id`` leaves that header to the proxy."""
    settings = settings or Settings()
    runner = runner or ModelRunner(str(settings.checkpoint), settings.device, settings.dtype, settings.max_pass_rows)
    state = ServiceState(settings, runner, Metrics())
    make_batcher = batcher

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        batcher = make_batcher(state)
        batcher.start()
        state.batcher = batcher
        state.tasks.append(asyncio.create_task(_load(state)))
        try:
            yield
        finally:
            state.draining = True
            await batcher.stop()

    app: FastAPI = FastAPIOffline(  # Swagger UI and ReDoc from the package's own assets, not a CDN
        title="discrete-wam",
        version="0.1.0",
        summary="Discrete-WAM world-policy model: plans, imagined futures and counterfactual surprise",
        lifespan=lifespan,
        static_url=DOCS_ASSETS.rstrip("/"),
    )
    app.state.svc = state
    register_errors(app)
    app.include_router(router)
    cfg, _ = read_config(runner.checkpoint)
    install_openapi(app, cfg, settings)
    app.add_middleware(ServiceMiddleware, state=state, echo_request_id=not proxy_sets_request_id)  # type: ignore[arg-type]
    return app


async def _load(state: ServiceState) -> None:
    """Load and warm up off the loop (on the model thread, or in the worker process), so the loop
    answers probes meanwhile."""
    assert state.batcher is not None
    try:
        await asyncio.wrap_future(state.batcher.load(state.settings.warmup))
        spec = state.spec
        d = spec.describe()
        state.metrics.model_info.info({k: str(d[k]) for k in ("name", "checkpoint", "device", "dtype")})
        state.metrics.weights_bytes.set(spec.weights_bytes)
        state.ready = True
        log.info("ready: %s on %s (%s)", spec.name, spec.device, spec.dtype)
    except Exception as e:  # noqa: BLE001 - reported by /readyz, logged here
        state.load_error = f"{type(e).__name__}: {e}"
        log.exception("loading the model failed")


__all__ = ["create_app", "ServiceState", "KINDS"]
