"""``dwam plan|imagine|surprise``: one request body from a file, answered by a local engine (the
same schemas and conversion code as the HTTP API) or by a running server (``--url``), and told as
a short summary, the whole answer as JSON, and/or a picture (``service.answer_pictures``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ValidationError

from model_core import InputError, WorldActionModel

from . import answer_pictures
from .calls import HANDLERS
from .calls.common import FieldError
from .client import Client
from .frame_codec import ImageError, decode_image
from .settings import Settings

MAX_PIXELS = 1 << 24


class BodyError(ValueError):
    """A request file that does not hold a valid body: one line naming the field."""


def read_body(path: str, route: str) -> tuple[dict, BaseModel]:
    """The file's JSON and its validated body, or ``BodyError`` naming the first bad field."""
    try:
        raw = json.loads(Path(path).read_text())
        return raw, HANDLERS[route].request.model_validate(raw)
    except (OSError, json.JSONDecodeError) as e:
        raise BodyError(f"{path}: {e}") from None
    except ValidationError as e:
        errors = e.errors()
        first = errors[0]
        loc = ".".join(["body", *(str(x) for x in first["loc"])])
        msg = first["msg"].removeprefix("Value error, ")
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise BodyError(f"{path}: {loc}: {msg}{more}") from None


def local_answer(engine: WorldActionModel, route: str, body: BaseModel) -> dict:
    """The route's answer from this engine, as the server gives it (without its timings): the
    same handler, with the default settings' limits."""
    handler = HANDLERS[route]
    try:
        works = handler.decode(body, engine, Settings())
    except (InputError, FieldError) as e:
        raise BodyError(str(e)) from None
    results = handler.predict(engine, works)
    return {"model": {"name": engine.name, "checkpoint": engine.checkpoint_id}, **handler.encode(engine, body, results)}


def remote_answer(client: Client, route: str, raw: dict) -> dict:
    return client.post(f"/v1/{route}", raw)


def context_frames(body: BaseModel, cfg: dict, engine: WorldActionModel | None) -> list[np.ndarray | None]:
    """The first scene's context frames: decoded from the body's images, or from its tokens by
    the engine's VQ decoder (None for each where there is no engine: a grey frame in pictures)."""
    scene = body.scene if body.scene is not None else body.scenes[0]
    if scene.frames is not None:
        try:
            return [decode_image(f, MAX_PIXELS) for f in scene.frames]
        except ImageError:
            return [None] * len(scene.frames)
    if engine is None:
        return [None] * cfg["n_context_frames"]
    return list(engine.decode_frames(np.asarray(scene.frame_tokens)))


def picture(route: str, answer: dict, body: BaseModel, cfg: dict, engine: WorldActionModel | None):
    """The answer's picture (a PIL image)."""
    if route == "surprise":
        return answer_pictures.surprise_chart(answer)
    frames = context_frames(body, cfg, engine)
    if route == "plan":
        return answer_pictures.plan_picture(frames[-1], answer, cfg)
    imagined = [decode_image(f, MAX_PIXELS) for f in answer["frames_png"] or []]
    return answer_pictures.imagine_strip(frames, imagined, answer["frame_times_s"], cfg)


def summary(route: str, answer: dict) -> str:
    """A few lines for a person: what was planned, imagined or found surprising."""
    lines = [f"model {answer['model']['name']} ({answer['model']['checkpoint'][:12]})"]
    if route == "plan":
        for i, res in enumerate(answer["results"]):
            for k, s in enumerate(res["samples"]):
                poses = np.asarray(s["poses"])
                d = s["decision"]
                at = "  ".join(f"{t} s ({poses[10 * t - 1, 0]:.1f}, {poses[10 * t - 1, 1]:+.1f})" for t in (1, 2, 3, 4))
                speed = np.hypot(*(poses[-1, :2] - poses[-2, :2])) / 0.1
                lines.append(
                    f"scene {i} sample {k}: {d['lateral']} / {d['longitudinal']} (p {d['probability']:.2f}); "
                    f"x, y m at {at}; {speed:.1f} m/s at 4 s; confidence {np.mean(s['confidence']):.2f}"
                )
    elif route == "imagine":
        n = len(answer["frame_times_s"])
        what = "frames" if answer.get("frames_png") else "visual tokens"
        times = ", ".join(f"+{t:g}" for t in answer["frame_times_s"])
        lines.append(f"imagined {n} future {what} at {times} s in {len(answer['round_stats'])} rounds")
    else:
        for it in answer["items"]:
            lateral = it["kind"] == "lateral_offset"
            name = f"lateral offset {it['lateral_offset_m']:+g} m" if lateral else f"counterfactual #{it['index']}"
            frames = " ".join(f"{v:.3f}" for v in it["per_frame"])
            lines.append(f"{name:24} surprise {it['surprise']:.4f} nats (per frame {frames})")
    return "\n".join(lines)
