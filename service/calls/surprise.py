"""``POST /v1/surprise``: its request and answer schemas, its work, its decode and encode (``SurpriseHandler``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, Field, model_validator

from model_core import Actions, EditOptions, LateralShift, ModelSpec, WorldActionModel
from model_core.calls import Cancelled
from model_core.geometry import TTC_HORIZONS_S
from model_core.inputs import CheckedScene

from ..responses import ModelId, Timings
from ..schemas import CLOSED, DEADLINE, EXAMPLE_SCENE, LATERAL_OFFSET_MAX_M, ActionsIn, SceneIn, VisualEditIn, contract
from ..settings import LIST_MAX, Settings
from .common import FieldError, checked_actions, checked_edit_options, future_frame_times, rounded, to_scene

# ----------------------------------------------------------------------------- request


class SurpriseRequest(BaseModel):
    """A scene, its factual actions and counterfactual ones (and/or lateral offsets of the factual
    trajectory) to score by how much they change the imagined future."""

    model_config = contract(
        example={"scene": EXAMPLE_SCENE, "lateral_offsets": [-3.0, -1.5, 1.5, 3.0]},
        nonempty_one=("counterfactuals", "lateral_offsets"),
    )
    scene: SceneIn = Field(description="the scene")
    factual: ActionsIn | None = Field(None, description="omit to use the model's own plan")
    counterfactuals: list[ActionsIn] = Field(
        default_factory=list,
        max_length=LIST_MAX,
        description="alternative action sequences (at most max_counterfactuals)",
    )
    lateral_offsets: list[
        Annotated[float, Field(ge=-LATERAL_OFFSET_MAX_M, le=LATERAL_OFFSET_MAX_M, description="m")]
    ] = Field(
        default_factory=list,
        max_length=LIST_MAX,
        description=f"metres left (+) / right (-) of the factual trajectory, each within +-{LATERAL_OFFSET_MAX_M:g} "
        "(at most max_counterfactuals)",
    )
    options: VisualEditIn = Field(default_factory=VisualEditIn, description="editing of the visual tokens")
    pixel_l1: bool = Field(False, description="also the mean absolute pixel difference of the decoded futures")
    deadline_ms: float | None = DEADLINE

    @model_validator(mode="after")
    def _something_to_compare(self) -> SurpriseRequest:
        if not self.counterfactuals and not self.lateral_offsets:
            raise ValueError("give counterfactuals or lateral_offsets (or both)")
        return self


# ----------------------------------------------------------------------------- answer


class SceneCheck(BaseModel):
    """The model's own check of a counterfactual's trajectory against the other cars and the road it
    reads off the frames (the decision head's scene term): present where the checkpoint has one."""

    model_config = CLOSED
    no_contact: bool = Field(description="no pose's box (grown by the collision margin) touches a car in the 4 s")
    time_on_road: float = Field(description="the share of the 4 s before it first leaves the road, squared, 0..1")
    no_ttc: bool = Field(
        description=f"keeping speed and heading from any pose, it hits no car ahead within {max(TTC_HORIZONS_S):g} s"
    )
    road_margin: float = Field(description="the least road logit along it: below 0 it leaves the road")


class SurpriseItem(BaseModel):
    """One counterfactual's surprise, and its risk where the checkpoint is calibrated."""

    model_config = CLOSED
    index: int = Field(description="position in the request: counterfactuals first, then lateral_offsets")
    kind: Literal["counterfactual", "lateral_offset"] = Field(description="which list it came from")
    lateral_offset_m: float | None = Field(None, description="the offset, for a lateral_offset")
    surprise: float = Field(description="mean over future frames of the per-token KL, nats")
    per_frame: list[float] = Field(description="per future frame, nats")
    pixel_l1: float | None = Field(None, description="mean absolute pixel difference (pixel_l1)")
    distance_m: float = Field(
        description="the mean distance of its trajectory from the factual one over the 4 s, m (as the model "
        "conditions on them: their action tokens' trajectories)"
    )
    risk: float | None = Field(
        None,
        description="the probability that this trajectory is unsafe within 4 s (a collision, or off the drivable "
        "area), calibrated on the validation split (the model card gives its reliability); null where the checkpoint "
        "has no calibration",
    )
    scene: SceneCheck | None = Field(None, description="the model's check against the cars and road it sees")


class SurpriseResponse(BaseModel):
    """Counterfactuals, riskiest first (by risk where the checkpoint gives one, else by surprise)."""

    model_config = CLOSED
    model: ModelId = Field(description="which model answered")
    items: list[SurpriseItem] = Field(description="riskiest first: highest risk, or highest surprise without one")
    frame_times_s: list[float] = Field(description="each future frame's time, s from now")
    timings: Timings = Field(description="where the time went")


# ----------------------------------------------------------------------------- work, decode, encode


@dataclass
class SurpriseWork:
    kind: ClassVar[str] = "surprise"
    scene: CheckedScene
    factual: Actions | None  # None: the model's own plan
    counterfactuals: list[Actions | LateralShift]
    options: EditOptions
    pixel_l1: bool

    @property
    def rows(self) -> int:
        return 1 + len(self.counterfactuals)  # the factual and each counterfactual


def counterfactual_list(
    cfs: list[ActionsIn], offsets: list[float], field: str, engine: ModelSpec, scene: CheckedScene
) -> list[Actions | LateralShift]:
    out: list[Actions | LateralShift] = [
        checked_actions(a, f"{field}[{k}]", engine, scene)
        for k, a in enumerate(cfs)  # type: ignore[misc]
    ]
    return out + [LateralShift(float(x)) for x in offsets]


def scene_check(scene: dict, k: int) -> dict:
    return {
        "no_contact": bool(scene["no_contact"][k] > 0.5),
        "time_on_road": round(float(scene["time_on_road"][k]), 6),
        "no_ttc": bool(scene["no_ttc"][k] > 0.5),
        "road_margin": round(float(scene["road_margin"][k]), 4),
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
                "per_frame": rounded(r.per_frame[k], 8),
                "pixel_l1": None if r.pixel_l1 is None else round(float(r.pixel_l1[k]), 6),
                "distance_m": round(float(r.distance_m[k]), 4),
                "risk": None if r.risk is None else round(float(r.risk[k]), 6),
                "scene": None if r.scene is None else scene_check(r.scene, k),
            }
        )
    items.sort(key=lambda it: (-(it["risk"] or 0.0), -it["surprise"]))
    return {"items": items, "frame_times_s": future_frame_times(engine)}


class SurpriseHandler:
    kind: ClassVar[str] = "surprise"
    request: ClassVar[type[BaseModel]] = SurpriseRequest
    heavy_encode: ClassVar[bool] = False

    def scenes(self, body: SurpriseRequest) -> list[SceneIn]:
        return [body.scene]

    def decode(self, body: SurpriseRequest, spec: ModelSpec, settings: Settings) -> list[SurpriseWork]:
        for name in ("counterfactuals", "lateral_offsets"):
            if len(getattr(body, name)) > settings.max_counterfactuals:
                raise FieldError(f"body.{name}", f"at most {settings.max_counterfactuals}")
        scene = to_scene(body.scene, "body.scene", spec, settings.max_image_pixels)
        cfs = counterfactual_list(body.counterfactuals, body.lateral_offsets, "body.counterfactuals", spec, scene)
        factual = checked_actions(body.factual, "body.factual", spec, scene)
        opts = checked_edit_options(body.options, "body.options", spec)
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
        return surprise_out(spec, r, len(body.counterfactuals), list(body.lateral_offsets))

    def round_stats(self, result) -> list:
        return []  # the rounds metrics count plans' and imagined futures' edits
