"""HTTP routes: thin. Decode -> queue -> encode, by each call kind's handler (``calls``)."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic_core import to_json
from starlette.exceptions import HTTPException

from model_core import PRESETS
from model_core.calls import MAX_ROUNDS
from schedulers import DEFAULT_SCHEDULER, REGISTRY

from .auth import key_accepted
from .batcher import DeadlineExceeded
from .calls import HANDLERS
from .calls.common import future_frame_times
from .calls.imagine import ImagineRequest, ImagineResponse
from .calls.plan import PlanRequest, PlanResponse
from .calls.surprise import SurpriseRequest, SurpriseResponse
from .responses import ErrorResponse, HealthResponse, ModelInfoResponse, ReadyResponse
from .state import ServiceState
from .work import KINDS, WorkItem

# every status a route can answer besides 200, and when (the OpenAPI's "responses")
ERRORS = {
    400: "the body could not be read (not UTF-8)",
    401: "the API key is missing or wrong (only with DWAM_API_KEY set)",
    408: "the request's body did not arrive within body_timeout_s",
    413: "the body is over max_body_bytes",
    422: "the request is invalid; error.fields names each bad field",
    429: "the queue is full; retry after Retry-After seconds",
    431: "the headers are over max_header_bytes",
    500: "an internal error (logged with the request id)",
    503: "the model is loading or the server is shutting down; retry after Retry-After seconds",
    504: "the deadline passed before the answer started",
}
RETRY_AFTER = {"Retry-After": {"description": "seconds to wait before retrying", "schema": {"type": "integer"}}}


class PrometheusText(Response):
    media_type = CONTENT_TYPE_LATEST


def errors(*codes: int) -> dict:
    return {
        c: {"model": ErrorResponse, "description": ERRORS[c], **({"headers": RETRY_AFTER} if c in (429, 503) else {})}
        for c in codes
    }


MODEL_ERRORS = errors(400, 401, 408, 413, 422, 429, 431, 500, 503, 504)
INFO_ERRORS = errors(401, 431, 500, 503)


# The dependencies are coroutines: FastAPI runs a plain function dependency on a worker thread,
# two thread hops per request (measured: an eighth of the serving layer's CPU time per plan).
async def svc(request: Request) -> ServiceState:
    return request.app.state.svc


State = Annotated[ServiceState, Depends(svc)]


async def require_api_key(request: Request, state: State) -> None:
    headers = {k.lower(): v for k, v in request.headers.items()}
    if not key_accepted(state.settings, headers):
        state.metrics.rejections.labels("unauthorized").inc()
        raise HTTPException(401, "missing or wrong API key", headers={"WWW-Authenticate": "Bearer"})


async def require_api_key_for_metrics(request: Request, state: State) -> None:
    """``/metrics`` needs the key too, unless ``open_metrics``."""
    if not state.settings.open_metrics:
        await require_api_key(request, state)


probes = APIRouter(tags=["probes"])
v1 = APIRouter(prefix="/v1", dependencies=[Depends(require_api_key)], tags=["model"])


# ----------------------------------------------------------------------------- helpers
class AnswerResponse(JSONResponse):
    """A model answer as JSON by pydantic's serializer (8x the standard library's speed on a plan's
    answer: 0.02 against 0.17 ms); a non-finite float, which no answer field allows, as null."""

    def render(self, content: Any) -> bytes:
        return to_json(content, inf_nan_mode="null")


async def _run_items(request: Request, state: State, items: list[WorkItem], deadline_ms: float | None) -> list:
    """Queue the items, wait for all of them within the deadline, give up if the client leaves."""
    assert state.batcher is not None
    budget = (deadline_ms or state.settings.default_deadline_ms) / 1e3
    deadline = time.monotonic() + budget
    for it in items:
        it.deadline = deadline
    gathered = asyncio.ensure_future(asyncio.gather(*(state.batcher.submit(it) for it in items)))
    watcher = asyncio.ensure_future(_wait_disconnect(request))
    try:
        done, _ = await asyncio.wait({gathered, watcher}, timeout=budget, return_when=asyncio.FIRST_COMPLETED)
        if gathered in done:
            results = gathered.result()
        elif watcher in done:
            _abandon(gathered)
            state.metrics.rejections.labels("client_gone").inc()
            raise HTTPException(499, "client closed the request")
        else:
            _abandon(gathered)
            raise DeadlineExceeded()
    finally:
        watcher.cancel()
    queue_ms = max(r[1] for r in results) * 1e3
    compute_ms = max(r[2] for r in results) * 1e3
    request.state.server_timing = {"queue": queue_ms, "compute": compute_ms}
    return [(r[0], {"queue_ms": round(queue_ms, 3), "compute_ms": round(compute_ms, 3)}) for r in results]


def _abandon(fut: asyncio.Future) -> None:
    """Cancel work nobody waits for any more, and retrieve its outcome (no "never retrieved" noise)."""
    fut.cancel()
    fut.add_done_callback(lambda f: f.cancelled() or f.exception())


async def _wait_disconnect(request: Request) -> None:
    """Returns once the client has gone. The body is read by now, so the server's next message is
    the disconnect: one wait per request, where polling every 50 ms woke the event loop hundreds
    of times a second under load and took the GIL from the model thread between its ops."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


def _model_id(state: ServiceState) -> dict:
    return {"name": state.spec.name, "checkpoint": state.spec.checkpoint_id}


async def _answer(kind: str, body: Any, request: Request, state: ServiceState) -> AnswerResponse:
    """Decode (checks naming the field; images decoded off the event loop, token scenes on it: a
    thread hop costs more than their checks), queue, encode."""
    handler, spec = HANDLERS[kind], state.spec
    if any(s.frames for s in handler.scenes(body)):
        works = await asyncio.to_thread(handler.decode, body, spec, state.settings)
    else:
        works = handler.decode(body, spec, state.settings)
    results = await _run_items(request, state, [WorkItem(w) for w in works], body.deadline_ms)
    for r, _ in results:
        for rounds in handler.round_stats(r):
            state.metrics.observe_rounds(kind, rounds)
    plain = [r for r, _ in results]
    out = (
        await asyncio.to_thread(handler.encode, spec, body, plain)
        if handler.heavy_encode
        else handler.encode(spec, body, plain)
    )
    return AnswerResponse({"model": _model_id(state), **out, "timings": results[0][1]})


# ----------------------------------------------------------------------------- routes
@v1.post("/plan", response_model=PlanResponse, responses=MODEL_ERRORS)
async def plan(body: PlanRequest, request: Request, state: State) -> Any:
    """Plan a 4 s ego trajectory for each scene: a decision token, then 40 action tokens edited
    in parallel for up to ``options.rounds`` rounds. Poses are ego-frame (x forward, y left,
    metres; heading in radians) at 0.1 .. 4.0 s, and NAVSIM's 8 poses at 0.5 .. 4.0 s."""
    return await _answer("plan", body, request, state)


@v1.post("/imagine", response_model=ImagineResponse, responses=MODEL_ERRORS)
async def imagine(body: ImagineRequest, request: Request, state: State) -> Any:
    """Imagine the future camera frames (``n_future_frames``, at ``frame_times_s``) that the
    given actions would lead to, or the model's own plan when ``actions`` is omitted."""
    return await _answer("imagine", body, request, state)


@v1.post("/surprise", response_model=SurpriseResponse, responses=MODEL_ERRORS)
async def surprise(body: SurpriseRequest, request: Request, state: State) -> Any:
    """Surprise S = KL(p(V_future | A, C) || p(V_future | A~, C)) of each counterfactual action
    sequence (and each lateral offset of the factual trajectory), in nats, per future frame and
    overall; riskiest first."""
    return await _answer("surprise", body, request, state)


@v1.get("/model", response_model=ModelInfoResponse, responses=INFO_ERRORS)
async def model_info(state: State) -> Any:
    """The loaded model: config, presets, schedulers with their parameter schemas, limits."""
    eng, s = state.spec, state.settings
    return {
        **eng.describe(),
        "presets": sorted(PRESETS),
        "schedulers": {
            name: {"description": cls.description, "parameters": cls.parameters()} for name, cls in REGISTRY.items()
        },
        "default_scheduler": DEFAULT_SCHEDULER,
        "decisions": {
            "count": eng.cfg.n_decisions,
            "lateral": eng.cfg.n_lateral,
            "longitudinal": eng.cfg.n_longitudinal,
            "top_d": eng.cfg.top_d,
        },
        "future_frame_times_s": future_frame_times(eng),
        "limits": {
            "max_scenes": s.max_scenes,
            "max_counterfactuals": s.max_counterfactuals,
            "max_samples": s.max_samples,
            "max_rounds": MAX_ROUNDS,
            "max_body_bytes": s.max_body_bytes,
            "max_image_pixels": s.max_image_pixels,
            "max_batch_size": s.max_batch_size,
            "max_batch_rows": s.max_batch_rows,
            "queue_size": s.queue_size,
        },
    }


@probes.get("/healthz", response_model=HealthResponse)
async def healthz() -> dict:
    """The process is alive."""
    return {"status": "ok"}


@probes.get(
    "/readyz",
    response_model=ReadyResponse,
    responses={503: {"model": ReadyResponse, "description": "loading, failed or draining"}},
)
async def readyz(state: State) -> Any:
    """200 once the weights are loaded and warmed up; 503 while loading, after a failed load
    and while draining."""
    if state.draining:
        return JSONResponse({"status": "draining"}, status_code=503)
    if state.load_error:
        return JSONResponse({"status": "failed", "reason": state.load_error}, status_code=503)
    if not state.ready:
        return JSONResponse({"status": "loading"}, status_code=503)
    return {"status": "ready", "checkpoint": state.spec.checkpoint_id}


@probes.get(
    "/metrics",
    dependencies=[Depends(require_api_key_for_metrics)],
    response_class=PrometheusText,
    responses={
        200: {"content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}}, "description": "Prometheus text"},
        **errors(401, 431, 500),
    },
)
async def metrics(state: State) -> Response:
    """Prometheus exposition."""
    if state.batcher is not None:
        for kind in KINDS:
            state.metrics.queue_depth.labels(kind).set(state.batcher.depth(kind))
    return PrometheusText(generate_latest(state.metrics.registry))


router = APIRouter()
router.include_router(probes)
router.include_router(v1)
