"""The API key: every route but the probes needs it when one is set (``DWAM_API_KEY``);
``/metrics`` and the API docs are open without it only where the settings say so."""

from __future__ import annotations

import secrets

from .settings import Settings

DOCS_PATHS = ("/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect")
DOCS_ASSETS = "/docs/assets/"  # the docs pages' scripts and styles: public, never need the key


def key_accepted(settings: Settings, headers: dict[str, str]) -> bool:
    """Whether these (lower-cased) request headers carry the key, as ``X-API-Key`` or a bearer
    token; always where no key is set. Compared in constant time."""
    key = settings.api_key
    if key is None:
        return True
    given = headers.get("x-api-key")
    auth = headers.get("authorization", "")
    if given is None and auth.lower().startswith("bearer "):
        given = auth[7:]
    return given is not None and secrets.compare_digest(given.encode(), key.get_secret_value().encode())


def path_needs_key(settings: Settings, path: str) -> bool:
    """Docs and the OpenAPI document need the key unless ``open_docs``."""
    return path in DOCS_PATHS and not settings.open_docs
