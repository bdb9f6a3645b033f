"""One handler per call kind, in LitServe's shape: ``decode`` (a validated request body -> checked,
typed work items, errors naming the request's field, before anything is queued), ``predict`` (a
batch of one kind's work -> the engine's results), ``encode`` (the results -> the answer's JSON,
the response model's fields). Decoding and encoding need the model's description alone
(``model_core.ModelSpec``: config, tokenizers, vocabulary), not its weights. The HTTP routes, the
model runner (and so the Ray replicas) and the one-shot CLI all go through these, so a call
kind's rules live here once."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from pydantic import BaseModel

from model_core import ModelSpec, WorldActionModel
from model_core.calls import Cancelled

from . import convert
from .schemas import ImagineRequest, PlanRequest, SceneIn, SurpriseRequest
from .settings import Settings
from .work import ImagineWork, PlanWork, SurpriseWork, Work


@dataclass(frozen=True)
class Limits:
    """The settings' limits that decoding applies."""

    max_scenes: int
    max_samples: int
    max_counterfactuals: int
    max_image_pixels: int

    @classmethod
    def of(cls, s: Settings) -> Limits:
        return cls(s.max_scenes, s.max_samples, s.max_counterfactuals, s.max_image_pixels)


class PlanHandler:
    kind: ClassVar[str] = "plan"
    request: ClassVar[type[BaseModel]] = PlanRequest
    heavy_encode: ClassVar[bool] = False  # encode off the event loop (PNG encoding)

    def scenes(self, body: PlanRequest) -> list[SceneIn]:
        return body.all_scenes()

    def decode(self, body: PlanRequest, spec: ModelSpec, limits: Limits) -> list[Work]:
        scenes_in = self.scenes(body)
        if len(scenes_in) > limits.max_scenes:
            raise convert.FieldError("body.scenes", f"at most {limits.max_scenes} scenes per request")
        if body.options.n_samples > limits.max_samples:
            raise convert.FieldError("body.options.n_samples", f"at most {limits.max_samples}")
        opts = convert.checked_plan_options(body.options, body.include, "body.options", spec)
        pairs = zip(scenes_in, body.scene_fields(), strict=True)
        return [PlanWork(convert.to_scene(s, f, spec, limits.max_image_pixels), opts) for s, f in pairs]

    def predict(self, engine: WorldActionModel, works: list[PlanWork], cancelled: Cancelled | None = None) -> list:
        return engine.plan([w.scene for w in works], [w.options for w in works], cancelled=cancelled)

    def encode(self, spec: ModelSpec, body: PlanRequest, results: list) -> dict[str, Any]:
        return {"results": [convert.plan_result_out(spec, r, body.include) for r in results]}

    def round_stats(self, result) -> list:
        """Each editing run's per-round stats (the rounds metrics): one per sample."""
        return [s.rounds for s in result.samples]


class ImagineHandler:
    kind: ClassVar[str] = "imagine"
    request: ClassVar[type[BaseModel]] = ImagineRequest
    heavy_encode: ClassVar[bool] = True

    def scenes(self, body: ImagineRequest) -> list[SceneIn]:
        return [body.scene]

    def decode(self, body: ImagineRequest, spec: ModelSpec, limits: Limits) -> list[Work]:
        scene = convert.to_scene(body.scene, "body.scene", spec, limits.max_image_pixels)
        actions = convert.checked_actions(body.actions, "body.actions", spec, scene)
        opts = convert.checked_edit_options(body.options, "body.options", spec)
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
        return convert.imagine_out(spec, r, body.return_frames, body.return_tokens)

    def round_stats(self, result) -> list:
        return [result.rounds]


class SurpriseHandler:
    kind: ClassVar[str] = "surprise"
    request: ClassVar[type[BaseModel]] = SurpriseRequest
    heavy_encode: ClassVar[bool] = False

    def scenes(self, body: SurpriseRequest) -> list[SceneIn]:
        return [body.scene]

    def decode(self, body: SurpriseRequest, spec: ModelSpec, limits: Limits) -> list[Work]:
        for name in ("counterfactuals", "lateral_offsets"):
            if len(getattr(body, name)) > limits.max_counterfactuals:
                raise convert.FieldError(f"body.{name}", f"at most {limits.max_counterfactuals}")
        scene = convert.to_scene(body.scene, "body.scene", spec, limits.max_image_pixels)
        cfs = convert.counterfactual_list(
            body.counterfactuals, body.lateral_offsets, "body.counterfactuals", spec, scene
        )
        factual = convert.checked_actions(body.factual, "body.factual", spec, scene)
        opts = convert.checked_edit_options(body.options, "body.options", spec)
        return [SurpriseWork(scene, factual, cfs, opts, body.pixel_l1)]

    def predict(self, engine: WorldActionModel, works: list[SurpriseWork], cancelled: Cancelled | None = None) -> list:
        return engine.surprise(
            [w.scene for w in works],
            [w.factual for w in works],
            [w.counterfactuals for w in works],
            [w.options for w in works],
            pixel_l1=any(w.pixel_l1 for w in works),
            cancelled=cancelled,
        )

    def encode(self, spec: ModelSpec, body: SurpriseRequest, results: list) -> dict[str, Any]:
        (r,) = results
        return convert.surprise_out(spec, r, len(body.counterfactuals), list(body.lateral_offsets))

    def round_stats(self, result) -> list:
        return []  # the rounds metrics count plans' and imagined futures' edits


Handler = PlanHandler | ImagineHandler | SurpriseHandler
HANDLERS: dict[str, Handler] = {h.kind: h for h in (PlanHandler(), ImagineHandler(), SurpriseHandler())}
