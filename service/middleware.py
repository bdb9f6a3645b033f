"""The service's ASGI middleware: request ids, Server-Timing, header and body limits, the key,
the readiness gate, admission before work (a full queue refuses before the body is read), metrics,
and a JSON 500 for anything unhandled."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
import uuid

from .auth import DOCS_ASSETS, DOCS_PATHS, key_accepted, path_needs_key
from .errors import BodyTooLarge, BodyTooSlow, error_body, headers_too_large, overloaded, unavailable
from .state import ServiceState
from .work import KINDS

log = logging.getLogger("dwam.service")

PROBES = ("/healthz", "/readyz", "/metrics")
OPEN_PATHS = PROBES + DOCS_PATHS  # answered while loading and draining
REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
MODEL_ROUTES = {f"/v1/{kind}": kind for kind in KINDS}  # POST routes whose work is queued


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
                body = headers_too_large(st.settings.max_header_bytes)
                await _send_json(send_wrapper, 431, body, {"Connection": "close"})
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
