"""``create_app()``: the FastAPI application around a ``ModelRunner`` and a ``Batcher``."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
import uuid
from collections.abc import Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException

from model_core import InputError
from model_core.checkpoint import read_config

from .auth import DOCS_ASSETS, DOCS_PATHS, key_accepted, path_needs_key
from .batcher import Batcher, DeadlineExceeded, Draining, QueueFull
from .convert import FieldError
from .metrics import Metrics
from .openapi import install_openapi
from .routes import router
from .runner import ModelRunner
from .settings import Settings
from .state import ServiceState
from .work import KINDS

log = logging.getLogger("dwam.service")

PROBES = ("/healthz", "/readyz", "/metrics")
OPEN_PATHS = PROBES + DOCS_PATHS  # answered while loading and draining
REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
MODEL_ROUTES = {f"/v1/{kind}": kind for kind in KINDS}  # POST routes whose work is queued


def local_batcher(state: ServiceState) -> Batcher:
    """The model in this process: batches collected on the loop, run on one model thread."""
    s = state.settings
    return Batcher(
        state.runner,
        max_batch_size=s.max_batch_size if s.batching else 1,
        max_wait_ms=s.max_wait_ms if s.batching else 0.0,
        queue_size=s.queue_size,
        on_batch=state.metrics.observe_batch,
        max_batch_rows=s.max_batch_rows,
    )


def create_app(
    settings: Settings | None = None,
    runner: ModelRunner | None = None,
    batcher: Callable[[ServiceState], Any] = local_batcher,
    proxy_sets_request_id: bool = False,
) -> FastAPI:
    """The service. ``batcher(state)`` makes what runs the model's work (``submit``, ``depth``,
    ``start``, ``stop``, ``executor``): by default ``local_batcher``; ``service.ray`` passes one
    that sends the work to Ray Serve replicas. The runner loads this process's engine (used to
    check inputs and encode answers; with the local batcher it also runs the model). Behind a
    proxy that answers with ``X-Request-Id`` itself (Ray Serve's, which hands the app the client's
    id or its own) ``proxy_sets_request_id`` leaves that header to the proxy."""
    settings = settings or Settings()
    runner = runner or ModelRunner(str(settings.checkpoint), settings.device, settings.dtype)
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
    _register_errors(app)
    app.include_router(router)
    cfg, _ = read_config(runner.checkpoint)
    install_openapi(app, cfg, settings)
    app.add_middleware(ServiceMiddleware, state=state, echo_request_id=not proxy_sets_request_id)  # type: ignore[arg-type]
    return app


async def _load(state: ServiceState) -> None:
    """Load and warm up on the model thread, so the loop answers probes meanwhile."""
    loop = asyncio.get_running_loop()
    assert state.batcher is not None
    try:
        engine = await loop.run_in_executor(state.batcher.executor, state.runner.load)
        if state.settings.warmup:
            await loop.run_in_executor(state.batcher.executor, state.runner.warmup)
        d = engine.describe()
        state.metrics.model_info.info({k: str(d[k]) for k in ("name", "checkpoint", "device", "dtype")})
        state.ready = True
        log.info("ready: %s on %s (%s)", engine.name, engine.device, engine.dtype)
    except Exception as e:  # noqa: BLE001 - reported by /readyz, logged here
        state.load_error = f"{type(e).__name__}: {e}"
        log.exception("loading the model failed")


# ----------------------------------------------------------------------------- errors
def error_body(kind: str, message: str, fields: list[dict] | None = None) -> dict:
    body: dict = {"error": {"type": kind, "message": message}}
    if fields is not None:
        body["error"]["fields"] = fields
    return body


def _loc(loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _register_errors(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        # built from exc.errors() without their "input": a payload is never echoed back
        fields = [{"field": _loc(e.get("loc", ())), "message": str(e.get("msg", "invalid"))} for e in exc.errors()]
        msg = "; ".join(f"{f['field']}: {f['message']}" for f in fields[:5])
        return JSONResponse(error_body("invalid_request", msg, fields), status_code=422)

    @app.exception_handler(FieldError)
    async def _field(request: Request, exc: FieldError):
        return JSONResponse(
            error_body(
                "invalid_request", f"{exc.field}: {exc.message}", [{"field": exc.field, "message": exc.message}]
            ),
            status_code=422,
        )

    @app.exception_handler(InputError)
    async def _input(request: Request, exc: InputError):
        field = f"body.{exc.field}"
        return JSONResponse(
            error_body("invalid_request", f"{field}: {exc.message}", [{"field": field, "message": exc.message}]),
            status_code=422,
        )

    @app.exception_handler(QueueFull)
    async def _full(request: Request, exc: QueueFull):
        app.state.svc.metrics.rejections.labels("queue_full").inc()
        body, headers = overloaded(exc)
        return JSONResponse(body, status_code=429, headers=headers)

    @app.exception_handler(Draining)
    async def _draining(request: Request, exc: Draining):
        app.state.svc.metrics.rejections.labels("draining").inc()
        msg = "the server shut down before this request was answered; retry"
        body, headers = unavailable(msg)
        return JSONResponse(body, status_code=503, headers=headers)

    @app.exception_handler(DeadlineExceeded)
    async def _deadline(request: Request, exc: DeadlineExceeded):
        app.state.svc.metrics.rejections.labels("deadline").inc()
        return JSONResponse(
            error_body("deadline_exceeded", "the request's deadline passed before it was answered"), status_code=504
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        return JSONResponse(
            error_body(HTTP_KINDS.get(exc.status_code, "http_error"), str(exc.detail)),
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )


def unavailable(message: str) -> tuple[dict, dict]:
    """A 503's body and headers (loading, draining, or drained before the answer)."""
    return error_body("unavailable", message), {"Retry-After": "1"}


def overloaded(exc: QueueFull) -> tuple[dict, dict]:
    """A 429's body and headers."""
    return error_body("overloaded", str(exc)), {"Retry-After": str(int(round(exc.retry_after_s)) or 1)}


HTTP_KINDS = {
    400: "invalid_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    408: "request_timeout",
    413: "payload_too_large",
}


# ----------------------------------------------------------------------------- middleware
class BodyTooLarge(StarletteHTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body is over the limit of {limit} bytes")


class BodyTooSlow(StarletteHTTPException):
    def __init__(self, timeout_s: float) -> None:
        super().__init__(408, f"the request body took over {timeout_s:g} s", headers={"Connection": "close"})


class ServiceMiddleware:
    """Request ids, Server-Timing, header and body limits, the readiness gate, metrics, and a JSON
    500 (with the request id, the connection kept) for anything unhandled, as plain ASGI."""

    def __init__(self, app, state: ServiceState, echo_request_id: bool = True) -> None:
        self.app, self.state, self.echo_request_id = app, state, echo_request_id

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        st, m = self.state, self.state.metrics
        start = time.perf_counter()
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = headers.get("x-request-id", "")
        rid = rid if REQUEST_ID.match(rid) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        path = scope.get("path", "")
        status_holder: dict = {"status": None}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status_holder["status"] = message["status"]
                timing = scope["state"].get("server_timing", {})
                parts = [f"{k};dur={v:.2f}" for k, v in timing.items()]
                parts.append(f"total;dur={(time.perf_counter() - start) * 1e3:.2f}")
                extra = [(b"server-timing", ", ".join(parts).encode())]
                if self.echo_request_id:
                    extra.append((b"x-request-id", rid.encode()))
                message = {**message, "headers": list(message.get("headers", [])) + extra}
            await send(message)

        m.in_flight.inc()
        try:
            header_bytes = sum(len(k) + len(v) + 4 for k, v in scope.get("headers", []))
            if header_bytes > st.settings.max_header_bytes:
                m.rejections.labels("headers_too_large").inc()
                msg = f"the headers are over the limit of {st.settings.max_header_bytes} bytes"
                await _send_json(send_wrapper, 431, error_body("http_error", msg), {"Connection": "close"})
                return
            if path_needs_key(st.settings, path) and not key_accepted(st.settings, headers):
                m.rejections.labels("unauthorized").inc()
                body = error_body("unauthorized", "missing or wrong API key")
                await _send_json(send_wrapper, 401, body, {"WWW-Authenticate": "Bearer"})
                return
            if path not in OPEN_PATHS and not path.startswith(DOCS_ASSETS) and (not st.ready or st.draining):
                reason = "draining" if st.draining else "not_ready"
                m.rejections.labels(reason).inc()
                msg = "the server is shutting down" if st.draining else "the model is still loading"
                await _send_json(send_wrapper, 503, *unavailable(msg))
                return
            kind = MODEL_ROUTES.get(path) if scope.get("method") == "POST" else None
            if kind is not None and st.batcher is not None and (refused := st.batcher.refusal(kind)) is not None:
                # admission before work: a full queue refuses before the body is read or decoded
                m.rejections.labels("queue_full").inc()
                await _send_json(send_wrapper, 429, *overloaded(refused))
                return
            limit = st.settings.max_body_bytes
            length = headers.get("content-length")
            if length is not None and length.isdigit() and int(length) > limit:
                m.rejections.labels("body_too_large").inc()
                await _send_json(
                    send_wrapper,
                    413,
                    error_body("payload_too_large", f"request body is over the limit of {limit} bytes"),
                )
                return
            received, body_done, timeout_s = 0, False, st.settings.body_timeout_s
            body_deadline: float | None = None  # the whole body within body_timeout_s of its first read

            async def receive_limited():
                nonlocal received, body_done, body_deadline
                if body_done:  # the body is in: what follows is a disconnect, however late
                    return await receive()
                if body_deadline is None:
                    body_deadline = time.monotonic() + timeout_s
                try:
                    message = await asyncio.wait_for(receive(), max(0.0, body_deadline - time.monotonic()))
                except TimeoutError:
                    m.rejections.labels("body_timeout").inc()
                    raise BodyTooSlow(timeout_s) from None
                if message["type"] == "http.request":
                    received += len(message.get("body", b""))
                    body_done = not message.get("more_body", False)
                    if received > limit:
                        m.rejections.labels("body_too_large").inc()
                        raise BodyTooLarge(limit)
                return message

            st.active += 1
            try:
                await self.app(scope, receive_limited, send_wrapper)
            except Exception:
                log.exception("internal error on %s (request %s)", path, rid)
                if status_holder["status"] is not None:
                    raise  # the answer has started: nothing to do but drop the connection
                await _send_json(send_wrapper, 500, error_body("internal", "internal error"))
            finally:
                st.active -= 1
        finally:
            m.in_flight.dec()
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            m.requests.labels(template, scope.get("method", ""), str(status_holder["status"] or 500)).inc()
            m.request_seconds.labels(template).observe(time.perf_counter() - start)


async def _send_json(send, status: int, body: dict, headers: dict | None = None) -> None:
    data = json.dumps(body).encode()
    hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]
    hdrs += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": hdrs})
    await send({"type": "http.response.body", "body": data})


__all__ = ["create_app", "ServiceState", "KINDS"]
