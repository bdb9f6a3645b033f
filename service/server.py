"""The HTTP server around the app: uvicorn with the connection limits of the settings.

uvicorn's own limits leave gaps a slow or hostile client can use: no time limit on a request's
headers (a connection that sends a byte every few seconds is held forever), no cap on open
connections that have not sent a request yet, and a complete header block of any size accepted
when it arrives in one read. ``GuardedH11`` closes each: headers must arrive within
``header_timeout_s`` of the connection or of the previous answer, and connections past
``max_connections`` are closed at once. The header-size limit (431) and the body-read timeout
(408) are the app middleware's (``service.app``).
"""

from __future__ import annotations

import asyncio
import time

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from .batcher import Draining
from .settings import Settings

ABORT_GRACE_S = 2.0  # after the drain grace: time for the 503s of aborted work to go out
SHUTDOWN_S = 5  # uvicorn's own shutdown, once drained
TIMEOUT_408 = b"HTTP/1.1 408 Request Timeout\r\ncontent-length: 0\r\nconnection: close\r\n\r\n"


class GuardedH11(H11Protocol):
    header_timeout_s: float = 10.0
    max_connections: int = 256

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._header_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            transport.close()
            return
        self._arm()

    def _idle(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _arm(self) -> None:
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_too_slow)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if self._idle() and not self.transport.is_closing():
            self.transport.write(TIMEOUT_408)
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        if self._idle() and self._header_timer is None:
            self._arm()  # the next request's headers start arriving
        super().data_received(data)
        if not self._idle():
            self._disarm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def protocol_for(settings: Settings) -> type[GuardedH11]:
    return type(
        "GuardedH11",
        (GuardedH11,),
        {"header_timeout_s": settings.header_timeout_s, "max_connections": settings.max_connections},
    )


def uvicorn_config(app, settings: Settings, **overrides) -> uvicorn.Config:
    """uvicorn's config for the app with the settings' limits (``overrides`` win)."""
    kw = dict(
        host=settings.host,
        port=settings.port,
        http=protocol_for(settings),
        h11_max_incomplete_event_size=settings.max_header_bytes,
        timeout_keep_alive=settings.keep_alive_s,
        limit_concurrency=settings.max_connections + 1,  # uvicorn counts the asking connection too
        timeout_graceful_shutdown=SHUTDOWN_S,  # the drain itself is DrainingServer's
        access_log=False,
    )
    return uvicorn.Config(app, **{**kw, **overrides})


class DrainingServer(uvicorn.Server):
    """SIGTERM or SIGINT: readiness answers 503 and new work is refused at once while the listener
    stays open; in-flight requests have ``drain_grace_s`` to finish; what is still running then is
    answered a JSON 503 with Retry-After; the exit is clean (0). A second signal exits at once."""

    def __init__(self, config: uvicorn.Config, state) -> None:
        super().__init__(config)
        self.state = state
        self.drain_started: float | None = None
        self.aborted_at: float | None = None

    def handle_exit(self, sig, frame) -> None:
        if self.drain_started is not None:
            super().handle_exit(sig, frame)
        else:
            self.state.draining = True
            self.drain_started = time.monotonic()
        # a drained shutdown is a clean exit, not a death by the signal uvicorn would re-raise
        self._captured_signals.clear()

    async def on_tick(self, counter: int) -> bool:
        if self.drain_started is not None and not self.should_exit:
            now = time.monotonic()
            if self.state.active == 0:
                self.should_exit = True
            elif self.aborted_at is None and now - self.drain_started >= self.state.settings.drain_grace_s:
                self.aborted_at = now
                if self.state.batcher is not None:
                    self.state.batcher.abort(Draining())
            elif self.aborted_at is not None and now - self.aborted_at >= ABORT_GRACE_S:
                self.should_exit = True
        return await super().on_tick(counter)
