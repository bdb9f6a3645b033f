"""The HTTP server around the app: uvicorn, its httptools parser, with the connection limits of the
settings.

uvicorn's own limits leave gaps a slow or hostile client can use: no time limit on a request's
headers (a connection that sends a byte every few seconds is held forever), no cap on open
connections that have not sent a request yet, and no limit on the size of a header block (the
parser keeps what arrives until the block ends). ``GuardedHttp`` closes each: headers must arrive
within ``header_timeout_s`` of the connection or of their own first byte, connections past
``max_connections`` are closed at once, and a header block still incomplete past
``max_header_bytes`` gets a 431 and the connection closes. The limit on a complete header block
(431) and the body-read timeout (408) are the app middleware's (``service.app``).

httptools rather than h11: a 429 round trip over a kept connection on 127.0.0.1 takes about half
as long (0.32-0.39 against 0.73-0.78 ms at the median; ``docs/experiments.md``).
"""

from __future__ import annotations

import asyncio
import json
import time

import uvicorn
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from .batcher import Draining
from .errors import headers_too_large
from .settings import Settings

ABORT_GRACE_S = 2.0  # after the drain grace: time for the 503s of aborted work to go out
SHUTDOWN_S = 5  # uvicorn's own shutdown, once drained
TIMEOUT_408 = b"HTTP/1.1 408 Request Timeout\r\ncontent-length: 0\r\nconnection: close\r\n\r\n"


class GuardedHttp(HttpToolsProtocol):
    # the settings' limits, set by ``protocol_for``
    header_timeout_s: float
    max_connections: int
    max_header_bytes: int

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._header_timer: asyncio.TimerHandle | None = None
        self._in_head = False  # a request's header block has begun and not ended
        self._head_bytes = 0  # bytes received meanwhile
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            transport.close()
            return
        self._arm()  # the first request's headers: from the connection

    def _arm(self) -> None:
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_too_slow)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _refuse(self, answer: bytes) -> None:
        if not self.transport.is_closing():
            self.transport.write(answer)
            self.transport.close()

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        self._refuse(TIMEOUT_408)

    # the parser's callbacks (a body still arriving after its answer, as after a 413, is no header)
    def on_message_begin(self) -> None:
        if self._header_timer is None:
            self._arm()  # a later request's headers: from their first byte
        self._in_head, self._head_bytes = True, 0
        super().on_message_begin()

    def on_headers_complete(self) -> None:
        self._in_head = False
        self._disarm()
        super().on_headers_complete()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self._in_head:
            self._head_bytes += len(data)
            if self._head_bytes > self.max_header_bytes:
                self._refuse(self._too_large())

    def _too_large(self) -> bytes:
        body = json.dumps(headers_too_large(self.max_header_bytes)).encode()
        head = "HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: application/json\r\n"
        return f"{head}content-length: {len(body)}\r\nconnection: close\r\n\r\n".encode() + body

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def protocol_for(settings: Settings) -> type[GuardedHttp]:
    limits = ("header_timeout_s", "max_connections", "max_header_bytes")
    return type("GuardedHttp", (GuardedHttp,), {k: getattr(settings, k) for k in limits})


def uvicorn_config(app, settings: Settings, **overrides) -> uvicorn.Config:
    """uvicorn's config for the app with the settings' limits (``overrides`` win)."""
    kw = dict(
        host=settings.host,
        port=settings.port,
        http=protocol_for(settings),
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
