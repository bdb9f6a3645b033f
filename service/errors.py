"""The service's error answers: one JSON shape (``{"error": {"type", "message", "fields"?}}``) for
every 4xx and 5xx, and the exception handlers that give it. A field error names the field and
never echoes the payload."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from model_core import InputError

from .batcher import DeadlineExceeded, Draining, QueueFull
from .calls.common import FieldError
from .model_process import ModelLost


def error_body(kind: str, message: str, fields: list[dict] | None = None) -> dict:
    body: dict = {"error": {"type": kind, "message": message}}
    if fields is not None:
        body["error"]["fields"] = fields
    return body


def headers_too_large(limit: int) -> dict:
    """The 431's body: from the middleware (a complete header block) or the server (one still arriving)."""
    return error_body("http_error", f"the headers are over the limit of {limit} bytes")


def _loc(loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def register_errors(app: FastAPI) -> None:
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

    @app.exception_handler(ModelLost)
    async def _lost(request: Request, exc: ModelLost):
        app.state.svc.metrics.rejections.labels("model_lost").inc()
        body, headers = unavailable("the model's process exited before answering; retry")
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


class BodyTooLarge(StarletteHTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body is over the limit of {limit} bytes")


class BodyTooSlow(StarletteHTTPException):
    def __init__(self, timeout_s: float) -> None:
        super().__init__(408, f"the request body took over {timeout_s:g} s", headers={"Connection": "close"})
