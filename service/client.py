"""Python clients (sync and async, httpx) for the service's HTTP API."""

from __future__ import annotations

from typing import Any

import httpx


class APIError(Exception):
    def __init__(self, status: int, body: Any, headers: httpx.Headers) -> None:
        msg = body.get("error", {}).get("message") if isinstance(body, dict) else str(body)
        super().__init__(f"HTTP {status}: {msg}")
        self.status, self.body, self.headers = status, body, headers


def _headers(api_key: str | None) -> dict:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def _answer(r: httpx.Response) -> dict:
    try:
        body = r.json()
    except ValueError:
        body = r.text
    if r.status_code >= 400:
        raise APIError(r.status_code, body, r.headers)
    return body


class Client:
    """``Client("http://127.0.0.1:8000").plan({"scene": ...})``; bodies as in the OpenAPI document."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 60.0, **kw) -> None:
        self.http = httpx.Client(base_url=base_url, headers=_headers(api_key), timeout=timeout, **kw)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def post(self, path: str, body: dict, **kw) -> dict:
        return _answer(self.http.post(path, json=body, **kw))

    def plan(self, body: dict, **kw) -> dict:
        return self.post("/v1/plan", body, **kw)

    def imagine(self, body: dict, **kw) -> dict:
        return self.post("/v1/imagine", body, **kw)

    def surprise(self, body: dict, **kw) -> dict:
        return self.post("/v1/surprise", body, **kw)

    def model(self) -> dict:
        return _answer(self.http.get("/v1/model"))

    def ready(self) -> bool:
        return self.http.get("/readyz").status_code == 200


class AsyncClient:
    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = 60.0, **kw) -> None:
        self.http = httpx.AsyncClient(base_url=base_url, headers=_headers(api_key), timeout=timeout, **kw)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self.http.aclose()

    async def post(self, path: str, body: dict, **kw) -> dict:
        return _answer(await self.http.post(path, json=body, **kw))

    async def plan(self, body: dict, **kw) -> dict:
        return await self.post("/v1/plan", body, **kw)

    async def imagine(self, body: dict, **kw) -> dict:
        return await self.post("/v1/imagine", body, **kw)

    async def surprise(self, body: dict, **kw) -> dict:
        return await self.post("/v1/surprise", body, **kw)

    async def model(self) -> dict:
        return _answer(await self.http.get("/v1/model"))

    async def ready(self) -> bool:
        return (await self.http.get("/readyz")).status_code == 200
