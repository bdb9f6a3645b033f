"""What the call kinds share: a request's scenes, actions and editing options decoded and checked
for the model (errors naming the request's field, ``FieldError``), and the answers' rounding and
frame times. Pure functions; nothing here knows about the web framework."""

from __future__ import annotations

import numpy as np

from model_core import Actions, EditOptions, InputError, ModelSpec, Scene
from model_core.inputs import CheckedScene

from ..frame_codec import ImageError, decode_image
from ..schemas import ActionsIn, EditIn, SceneIn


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


def checked_edit_options(o: EditIn, field: str, engine: ModelSpec) -> EditOptions:
    """The editing options of ``imagine`` and ``surprise``, checked as ``plan.checked_plan_options``."""
    opts = EditOptions(scheduler=o.scheduler, scheduler_params=dict(o.scheduler_params), rounds=o.rounds, seed=o.seed)
    try:
        return engine.check_options(opts)
    except InputError as e:
        raise rebase(e, "options", field) from None


# ----------------------------------------------------------------------------- responses
def rounded(a: np.ndarray, digits: int = 4) -> list:
    return np.round(np.asarray(a, dtype=np.float64), digits).tolist()


def future_frame_times(engine: ModelSpec) -> list[float]:
    cfg = engine.cfg
    return [round((k + 1) * cfg.future_frame_interval_s, 3) for k in range(cfg.n_future_frames)]
