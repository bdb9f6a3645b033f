"""Requests -> engine inputs and engine results -> response bodies. Pure functions shared by the
HTTP routes and the one-shot CLI; nothing here knows about the web framework."""

from __future__ import annotations

import numpy as np

from model_core import Actions, EditOptions, InputError, LateralShift, ModelSpec, PlanOptions, Scene
from model_core.calls import PlanResult
from model_core.inputs import CheckedScene

from .images import ImageError, decode_image, encode_png
from .schemas import ActionsIn, EditIn, PlanInclude, PlanOptionsIn, SceneIn

TOPK_PROBABILITIES = 8


class FieldError(ValueError):
    """Bad input found outside the schema; ``field`` is a dotted path such as ``body.scene.frames[1]``."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def rebase(err: InputError, engine_prefix: str, field: str) -> FieldError:
    """An engine error about ``scenes[0]`` (say) restated about the request's ``field``."""
    name = err.field
    if name.startswith(engine_prefix):
        name = field + name[len(engine_prefix) :]
    else:
        name = f"{field}.{name}"
    return FieldError(name, err.message)


def to_scene(s: SceneIn, field: str, engine: ModelSpec, max_pixels: int) -> CheckedScene:
    """Decode and check a scene (pixels through the image checks, shapes and ranges through the
    model's own checks) so that errors name the request's field before anything is queued; the
    checked scene is not checked again where it runs."""
    frames = None
    if s.frames is not None:
        decoded = []
        for k, data in enumerate(s.frames):
            try:
                decoded.append(decode_image(data, max_pixels))
            except ImageError as e:
                raise FieldError(f"{field}.frames[{k}]", str(e)) from None
        shapes = {f.shape for f in decoded}
        if len(shapes) > 1:
            raise FieldError(f"{field}.frames", "all frames must have the same size")
        frames = np.stack(decoded) if decoded else np.zeros((0, 1, 1, 3), np.uint8)
    scene = Scene(
        velocity=tuple(s.ego.velocity),
        acceleration=tuple(s.ego.acceleration),
        yaw_rate=s.ego.yaw_rate,
        command=s.command,
        frames=frames,
        frame_tokens=None if s.frame_tokens is None else _token_array(s.frame_tokens, f"{field}.frame_tokens"),
    )
    try:
        return engine.check_scene(scene)
    except InputError as e:
        raise rebase(e, "scene", field) from None


def _token_array(rows: list[list[int]], field: str) -> np.ndarray:
    if len({len(r) for r in rows}) > 1:
        raise FieldError(field, "every frame must have the same number of tokens")
    return np.asarray(rows, dtype=np.int64)


def checked_actions(a: ActionsIn | None, field: str, engine: ModelSpec, scene: Scene) -> Actions | None:
    """``to_actions`` plus the engine's checks, errors naming the request's field."""
    actions = to_actions(a)
    if actions is not None:
        try:
            engine.check_actions(actions, scene, field)
        except InputError as e:
            raise FieldError(e.field, e.message) from None
    return actions


def to_actions(a: ActionsIn | None) -> Actions | None:
    if a is None:
        return None
    return Actions(
        trajectory=None if a.trajectory is None else _rect(a.trajectory),
        accelerations=None if a.accelerations is None else np.asarray(a.accelerations, dtype=np.float64),
        tokens=None if a.tokens is None else np.asarray(a.tokens, dtype=np.int64),
    )


def _rect(rows: list[list[float]]) -> np.ndarray:
    width = min(len(r) for r in rows) if rows else 2
    return np.asarray([r[:width] for r in rows], dtype=np.float64).reshape(len(rows), width)


def checked_plan_options(o: PlanOptionsIn, include: PlanInclude, field: str, engine: ModelSpec) -> PlanOptions:
    """``plan_options`` plus the model's checks (scheduler and its parameters, decision index,
    top-D), errors naming the request's field; the scheduler built once, here."""
    try:
        return engine.check_plan_options(plan_options(o, include))
    except InputError as e:
        raise rebase(e, "options", field) from None


def plan_options(o: PlanOptionsIn, include: PlanInclude) -> PlanOptions:
    return PlanOptions(
        scheduler=o.scheduler,
        scheduler_params=dict(o.scheduler_params),
        rounds=o.rounds,
        decision=o.decision,
        top_d=o.top_d,
        n_samples=o.n_samples,
        decoding=o.decoding,
        temperature=o.temperature,
        seed=o.seed,
        return_probabilities=include.probabilities,
    )


def checked_edit_options(o: EditIn, field: str, engine: ModelSpec) -> EditOptions:
    """The editing options of ``imagine`` and ``surprise``, checked as ``checked_plan_options``."""
    opts = EditOptions(scheduler=o.scheduler, scheduler_params=dict(o.scheduler_params), rounds=o.rounds, seed=o.seed)
    try:
        return engine.check_edit_options(opts)
    except InputError as e:
        raise rebase(e, "options", field) from None


def counterfactual_list(
    cfs: list[ActionsIn], offsets: list[float], field: str, engine: ModelSpec, scene: Scene
) -> list[Actions | LateralShift]:
    out: list[Actions | LateralShift] = [
        checked_actions(a, f"{field}[{k}]", engine, scene)
        for k, a in enumerate(cfs)  # type: ignore[misc]
    ]
    return out + [LateralShift(float(x)) for x in offsets]


# ----------------------------------------------------------------------------- responses
def _floats(a: np.ndarray, digits: int = 4) -> list:
    return np.round(np.asarray(a, dtype=np.float64), digits).tolist()


def decision_out(engine: ModelSpec, index: int, probability: float) -> dict:
    m = engine.decisions.meaning(index)
    return {
        "index": index,
        "probability": round(float(probability), 6),
        "lateral": m.lateral,
        "longitudinal": m.longitudinal,
        "curvature_per_m": round(m.curvature_per_m, 5),
        "longitudinal_accel_mps2": round(m.longitudinal_accel_mps2, 3),
    }


def plan_result_out(engine: ModelSpec, r: PlanResult, include: PlanInclude) -> dict:
    samples = []
    for s in r.samples:
        out = {
            "poses": _floats(s.poses),
            "navsim_poses": _floats(s.navsim_poses),
            "accelerations": _floats(s.accelerations),
            "decision": decision_out(engine, s.decision_index, s.decision_probability),
            "confidence": _floats(s.confidence),
            "entropy": _floats(s.entropy),
            "rounds_used": len(s.rounds),
        }
        if include.round_stats:
            out["round_stats"] = [st.to_dict() for st in s.rounds]
        if include.tokens:
            out["action_tokens"] = s.action_tokens.tolist()
        if include.probabilities and s.probabilities is not None:
            top = np.argsort(-s.probabilities, axis=-1)[:, :TOPK_PROBABILITIES]
            out["probabilities"] = [
                {"tokens": t.tolist(), "probabilities": _floats(s.probabilities[i, t], 6)} for i, t in enumerate(top)
            ]
        samples.append(out)
    return {"samples": samples, "decision_topk": [decision_out(engine, k, p) for k, p in r.decision_topk]}


def future_frame_times(engine: ModelSpec) -> list[float]:
    cfg = engine.cfg
    return [round((k + 1) * cfg.future_frame_interval_s, 3) for k in range(cfg.n_future_frames)]


def imagine_out(engine: ModelSpec, r, return_frames: bool, return_tokens: bool) -> dict:
    return {
        "frames_png": [encode_png(f) for f in r.frames] if return_frames and r.frames is not None else None,
        "frame_times_s": future_frame_times(engine),
        "visual_tokens": r.future_tokens.tolist() if return_tokens else None,
        "action_tokens": r.action_tokens.tolist(),
        "round_stats": [st.to_dict() for st in r.rounds],
    }


def surprise_out(engine: ModelSpec, r, n_counterfactuals: int, offsets: list[float]) -> dict:
    items = []
    for k in range(len(r.overall)):
        lateral = k >= n_counterfactuals
        items.append(
            {
                "index": k,
                "kind": "lateral_offset" if lateral else "counterfactual",
                "lateral_offset_m": offsets[k - n_counterfactuals] if lateral else None,
                "surprise": round(float(r.overall[k]), 8),
                "per_frame": _floats(r.per_frame[k], 8),
                "pixel_l1": None if r.pixel_l1 is None else round(float(r.pixel_l1[k]), 6),
            }
        )
    items.sort(key=lambda it: -it["surprise"])
    return {"items": items, "frame_times_s": future_frame_times(engine)}
