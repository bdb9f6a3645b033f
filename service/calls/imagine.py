"""``POST /v1/imagine``: its request and answer schemas, its work, its decode and encode (``ImagineHandler``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from pydantic import BaseModel, Field

from model_core import Actions, EditOptions, ModelSpec, WorldActionModel
from model_core.calls import Cancelled
from model_core.inputs import CheckedScene

from ..frame_codec import encode_png
from ..responses import ModelId, RoundStatsOut, Timings
from ..schemas import CLOSED, DEADLINE, EXAMPLE_SCENE, ActionsIn, SceneIn, VisualEditIn, contract
from ..settings import Settings
from .common import checked_actions, checked_edit_options, future_frame_times, to_scene

# ----------------------------------------------------------------------------- request


class ImagineRequest(BaseModel):
    """A scene and the actions whose future frames to imagine."""

    model_config = contract(example={"scene": EXAMPLE_SCENE, "actions": {"accelerations": [[0.0, 0.0]] * 40}})
    scene: SceneIn = Field(description="the scene")
    actions: ActionsIn | None = Field(None, description="omit to imagine the model's own plan")
    options: VisualEditIn = Field(default_factory=VisualEditIn, description="editing of the visual tokens")
    return_frames: bool = Field(True, description="decode the imagined frames to PNG")
    return_tokens: bool = Field(False, description="return the imagined frames' visual token ids")
    deadline_ms: float | None = DEADLINE


# ----------------------------------------------------------------------------- answer


class ImagineResponse(BaseModel):
    """The imagined future."""

    model_config = CLOSED
    model: ModelId = Field(description="which model answered")
    frames_png: list[str] | None = Field(None, description="base64 PNG per future frame (return_frames)")
    frame_times_s: list[float] = Field(description="each future frame's time, s from now")
    visual_tokens: list[list[int]] | None = Field(None, description="token ids per future frame (return_tokens)")
    action_tokens: list[int] = Field(description="the action tokens imagined under")
    round_stats: list[RoundStatsOut] = Field(description="per editing round of the visual tokens")
    timings: Timings = Field(description="where the time went")


# ----------------------------------------------------------------------------- work, decode, encode


@dataclass
class ImagineWork:
    kind: ClassVar[str] = "imagine"
    scene: CheckedScene
    actions: Actions | None  # None: the model's own plan
    options: EditOptions
    decode: bool  # decode the imagined frames to pixels

    @property
    def rows(self) -> int:
        return 1  # one imagined future


def imagine_out(engine: ModelSpec, r, return_frames: bool, return_tokens: bool) -> dict:
    return {
        "frames_png": [encode_png(f) for f in r.frames] if return_frames and r.frames is not None else None,
        "frame_times_s": future_frame_times(engine),
        "visual_tokens": r.future_tokens.tolist() if return_tokens else None,
        "action_tokens": r.action_tokens.tolist(),
        "round_stats": [st.to_dict() for st in r.rounds],
    }


class ImagineHandler:
    kind: ClassVar[str] = "imagine"
    request: ClassVar[type[BaseModel]] = ImagineRequest
    heavy_encode: ClassVar[bool] = True

    def scenes(self, body: ImagineRequest) -> list[SceneIn]:
        return [body.scene]

    def decode(self, body: ImagineRequest, spec: ModelSpec, settings: Settings) -> list[ImagineWork]:
        scene = to_scene(body.scene, "body.scene", spec, settings.max_image_pixels)
        actions = checked_actions(body.actions, "body.actions", spec, scene)
        opts = checked_edit_options(body.options, "body.options", spec)
        return [ImagineWork(scene, actions, opts, body.return_frames)]

    def predict(self, engine: WorldActionModel, works: list[ImagineWork], cancelled: Cancelled | None = None) -> list:
        return engine.imagine(
            [w.scene for w in works],
            [w.actions for w in works],
            [w.options for w in works],
            decode=any(w.decode for w in works),
            cancelled=cancelled,
        )

    def encode(self, spec: ModelSpec, body: ImagineRequest, results: list) -> dict[str, Any]:
        (r,) = results
        return imagine_out(spec, r, body.return_frames, body.return_tokens)

    def round_stats(self, result) -> list:
        return [result.rounds]
