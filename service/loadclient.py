"""A lean HTTP/1.1 client for load generation (``dwam loadtest``, the benchmarks): keep-alive
connections over asyncio streams, bodies encoded once by the caller, answers read by
Content-Length or chunked.

A load generator that shares the machine with the server should cost as little as it can: with
httpx a plan request cost the generator 3.5-3.9 ms of CPU on the 2-vCPU dev machine, about a tenth
of a core at 32 req/s taken from the server it measures, and a round trip to ``/healthz`` at the
median 1.7-2.7 ms against 0.8-1.1 ms over a bare connection; what a latency figure then shows is
largely the client. Plain ``http://`` and ``https://`` only; no redirects, cookies or proxies.
"""

from __future__ import annotations

import asyncio
import json
import ssl
from dataclasses import dataclass
from urllib.parse import urlsplit


class HTTPError(Exception):
    """The connection failed, closed early, sent what is not HTTP, or the answer timed out."""


@dataclass
class Response:
    status: int
    headers: dict[str, str]  # lower-cased names; a repeated header keeps its last value
    content: bytes

    def json(self):
        return json.loads(self.content)


class _Connection:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    def close(self) -> None:
        self.writer.close()

    async def exchange(self, request: bytes) -> tuple[Response, bool]:
        """Send one request; its answer and whether the connection may be used again."""
        self.writer.write(request)
        await self.writer.drain()
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        version, _, rest = lines[0].partition(" ")
        if not version.startswith("HTTP/1."):
            raise HTTPError(f"not an HTTP/1 answer: {lines[0][:80]!r}")
        status = int(rest[:3])
        headers = {}
        for line in lines[1:]:
            if line:
                name, _, value = line.partition(":")
                headers[name.strip().lower()] = value.strip()
        if headers.get("transfer-encoding", "").lower() == "chunked":
            content = await self._chunked()
        else:
            content = await self.reader.readexactly(int(headers.get("content-length", "0")))
        reusable = headers.get("connection", "").lower() != "close" and version == "HTTP/1.1"
        return Response(status, headers, content), reusable

    async def _chunked(self) -> bytes:
        parts = []
        while size := int((await self.reader.readuntil(b"\r\n")).split(b";")[0], 16):
            parts.append(await self.reader.readexactly(size))
            await self.reader.readexactly(2)
        while await self.reader.readuntil(b"\r\n") != b"\r\n":  # trailers
            pass
        return b"".join(parts)


class Client:
    """A pool of keep-alive connections to one server: a request takes an idle connection or
    opens one, and gives it back once its answer is read (a closed-loop worker so keeps one).

        async with Client("http://127.0.0.1:8000", timeout=60) as c:
            r = await c.request("POST", "/v1/plan", body)  # body: bytes of JSON
    """

    def __init__(self, url: str, headers: dict[str, str] | None = None, timeout: float = 60.0) -> None:
        u = urlsplit(url)
        if u.scheme not in ("http", "https") or not u.hostname:
            raise ValueError(f"an http:// or https:// URL with a host is needed, not {url!r}")
        self.host, self.ssl = u.hostname, u.scheme == "https"
        self.port = u.port or (443 if self.ssl else 80)
        self.prefix = u.path.rstrip("/")
        host = u.netloc.rpartition("@")[2]
        extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
        self._head = f"host: {host}\r\n{extra}"
        self.timeout = timeout
        self._idle: list[_Connection] = []

    async def __aenter__(self) -> Client:
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for c in self._idle:
            c.close()
        self._idle.clear()

    async def _connect(self) -> _Connection:
        context = ssl.create_default_context() if self.ssl else None
        return _Connection(*await asyncio.open_connection(self.host, self.port, ssl=context))

    async def request(self, method: str, path: str, body: bytes | None = None) -> Response:
        head = f"{method} {self.prefix}{path} HTTP/1.1\r\n{self._head}"
        if body is not None:
            head += f"content-type: application/json\r\ncontent-length: {len(body)}\r\n"
        request = (head + "\r\n").encode("latin-1") + (body or b"")
        try:
            async with asyncio.timeout(self.timeout):
                while self._idle:  # a kept connection the server has closed meanwhile: the next one
                    conn = self._idle.pop()
                    try:
                        return await self._exchange(conn, request)
                    except (ConnectionResetError, BrokenPipeError):
                        continue
                    except asyncio.IncompleteReadError as e:
                        if e.partial:
                            raise
                return await self._exchange(await self._connect(), request)
        except TimeoutError as e:
            raise HTTPError(f"no answer within {self.timeout} s") from e
        except (OSError, EOFError, ValueError, asyncio.LimitOverrunError) as e:
            # an IncompleteReadError is an EOFError: the server closed the connection mid-answer
            raise HTTPError(f"{type(e).__name__}: {e}") from e

    async def _exchange(self, conn: _Connection, request: bytes) -> Response:
        reusable = False
        try:
            response, reusable = await conn.exchange(request)
        finally:
            if reusable:
                self._idle.append(conn)
            else:
                conn.close()
        return response

    async def get(self, path: str) -> Response:
        return await self.request("GET", path)

    async def post(self, path: str, body: bytes) -> Response:
        return await self.request("POST", path, body)
