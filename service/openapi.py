"""The OpenAPI document, made to tell the truth about this server: the loaded model's shapes and
id ranges (frames per scene, tokens per frame, codebook and action vocabulary, decisions), the
settings' limits, the headers every answer carries, and the API key where one is set.

The schemas (``service.schemas``) hold what is fixed; what depends on the checkpoint or the
settings is written in here, from the same values the server checks against."""

from __future__ import annotations

import json

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from model_core import ModelConfig

from .settings import ROOT, Settings

IMAGE_FORMAT = "image"  # a base64 PNG or JPEG of the model's camera size or aspect
# base64 (RFC 4648, padded, no line breaks) of a file starting with PNG's or JPEG's magic bytes
# (``images.PNG_MAGIC``: "iVBORw0KGgo" and a 12th character; ``images.JPEG_MAGIC``: "/9j/")
IMAGE_PATTERN = r"^(iVBORw0KGgo[A-Za-z0-9+/]|/9j/)([A-Za-z0-9+/]{4})*([A-Za-z0-9+/]{2}==|[A-Za-z0-9+/]{3}=)?$"
ANSWER_HEADERS = {
    "X-Request-Id": {
        "description": "the request's id: the client's X-Request-Id when well formed, else a new one",
        "schema": {"type": "string"},
    },
    "Server-Timing": {"description": "queue, compute and total time, ms", "schema": {"type": "string"}},
}


def install_openapi(app: FastAPI, cfg: ModelConfig, settings: Settings) -> None:
    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
            tell_the_truth(schema, cfg, settings)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def integer_bounds(node) -> None:
    """FastAPI's OpenAPI model holds bounds as floats (``2**53 - 1`` would be written
    9007199254740991.0); an integer's bounds are written back as integers."""
    if isinstance(node, dict):
        if node.get("type") == "integer":
            for k in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"):
                if isinstance(node.get(k), float) and node[k].is_integer():
                    node[k] = int(node[k])
        for v in node.values():
            integer_bounds(v)
    elif isinstance(node, list):
        for v in node:
            integer_bounds(v)


EXAMPLE = ROOT / "examples" / "highway-dense"  # a real scene of the test split (examples/README.md)
EXAMPLE_FRAME_PIXELS = 256 * 128  # its frames' size


def real_examples(c: dict, cfg: ModelConfig, s: Settings) -> None:
    """The request bodies' examples: a real scene (``EXAMPLE``), where its frames fit the model
    and the settings' limits (else the schemas' own examples stay)."""
    if EXAMPLE_FRAME_PIXELS > s.max_image_pixels:
        return
    for schema, route in (("PlanRequest", "plan"), ("ImagineRequest", "imagine"), ("SurpriseRequest", "surprise")):
        path = EXAMPLE / f"{route}.json"
        if not path.exists() or path.stat().st_size > s.max_body_bytes:
            continue
        if len((body := json.loads(path.read_text()))["scene"]["frames"]) == cfg.n_context_frames:
            c[schema]["examples"] = [body]


def camera_contract(cfg: ModelConfig) -> str:
    """What the frames must show: the camera of the model's training logs (the README's input contract)."""
    col, row = cfg.camera_ego_px
    ppm = cfg.camera_px_per_m
    return (
        f"the {cfg.n_context_frames} latest camera frames, oldest first, {cfg.context_frame_interval_s:g} s apart, "
        f"the current one last: highway-env's top-down render rotated so that the ego drives to the right of "
        f"the image (its left up), {ppm:g} px per metre, the ego's centre at pixel (column {col:g}, row {row:g}): "
        f"{(cfg.image_width - col) / ppm:g} m ahead, {col / ppm:g} m behind, {row / ppm:g} m to each side; the ego "
        "green (RGB 50, 200, 0), other cars blue, lanes white on grey"
    )


def tell_the_truth(schema: dict, cfg: ModelConfig, s: Settings) -> None:
    integer_bounds(schema)
    c = schema["components"]["schemas"]
    F, N, A = cfg.n_context_frames, cfg.tokens_per_frame, cfg.n_action_tokens

    real_examples(c, cfg, s)
    frames = c["SceneIn"]["properties"]["frames"]
    frames.update(minItems=F, maxItems=F, description=camera_contract(cfg))
    frames["items"].update(
        format=IMAGE_FORMAT,
        contentEncoding="base64",
        contentMediaType="image/png",
        pattern=IMAGE_PATTERN,
        maxLength=s.max_body_bytes,
        description=f"base64 PNG (or JPEG), RGB, {cfg.image_width}x{cfg.image_height} or the same aspect ratio, "
        f"at most {s.max_image_pixels} pixels",
    )
    tokens = c["SceneIn"]["properties"]["frame_tokens"]
    tokens.update(minItems=F, maxItems=F)
    tokens["items"].update(minItems=N, maxItems=N)
    tokens["items"]["items"]["maximum"] = cfg.codebook_size - 1

    act = c["ActionsIn"]["properties"]
    act["tokens"].update(minItems=A, maxItems=A)
    act["tokens"]["items"]["maximum"] = cfg.action_vocab - 1
    act["accelerations"].update(minItems=A, maxItems=A)
    act["trajectory"].pop("maxItems", None)
    act["trajectory"]["anyOf"] = [{"minItems": n, "maxItems": n} for n in (A, 8)]

    opts = c["PlanOptionsIn"]["properties"]
    next(a for a in opts["decision"]["anyOf"] if a.get("type") == "integer")["maximum"] = cfg.n_decisions - 1
    next(a for a in opts["top_d"]["anyOf"] if a.get("type") == "integer")["maximum"] = cfg.n_decisions
    opts["n_samples"]["maximum"] = s.max_samples
    c["PlanRequest"]["properties"]["scenes"]["maxItems"] = s.max_scenes
    for name in ("counterfactuals", "lateral_offsets"):
        c["SurpriseRequest"]["properties"][name]["maxItems"] = s.max_counterfactuals

    for path in schema["paths"].values():
        for op in path.values():
            for answer in op.get("responses", {}).values():
                answer.setdefault("headers", {}).update(ANSWER_HEADERS)
    if s.api_key is not None:
        schema["components"]["securitySchemes"] = {
            "apiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key"},
            "bearer": {"type": "http", "scheme": "bearer"},
        }
        for p, path in schema["paths"].items():
            if p.startswith("/v1/") or (p == "/metrics" and not s.open_metrics):
                for op in path.values():
                    op["security"] = [{"apiKey": []}, {"bearer": []}]
