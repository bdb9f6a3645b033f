"""Model configuration: one dataclass and its named presets.

Every number that shapes the model lives here. ``paper-1b`` follows the paper's appendix
"Model Structure Design" and "Token Design"; ``tiny`` is the embedded default's size;
``test`` is small enough that every unit test runs in well under a second.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from typing import Any

CONFIG_VERSION = 5
# Named path-primitive sets of the decision vocabulary (``decision_paths``), each the tightest
# curvature of its quadratically spaced arcs (``decisions.arc_profiles``), 1/m: "arcs-15m" is the
# first checkpoints'; "arcs-8m" reaches an 8 m radius, which the racetrack's 15 m curves need to
# come back from their outside (the oracle, ``training.oracle``: off the track in 5% of validation
# episodes against 100%)
PATH_SETS: dict[str, float] = {"arcs-15m": 1.0 / 15.0, "arcs-8m": 1.0 / 8.0}
# the fields each format version added, with the value that reads an older checkpoint as it was
# served: version 2 added the decision vocabulary's path set and the actions' tube around it,
# version 3 the decision tower and the decision head's path term, version 4 its scene term
# the features of a counterfactual's risk (``risk.risk_features``), in the order of ``risk_weights``
RISK_FEATURES = ("contact", "off_road", "ttc", "road_margin", "log_surprise", "distance")
ADDED_FIELDS: dict[int, dict[str, Any]] = {
    2: {"decision_paths": "arcs-15m", "decision_tube_mps2": None},
    3: {"decision_tower": False, "decision_path_head": False},
    4: {"decision_scene_head": False},
    5: {"risk_weights": (), "scene_head_layers": 2},
}


@dataclass
class ModelConfig:
    name: str = "custom"
    # backbone (Qwen3-style decoder)
    d_model: int = 256
    n_layers: int = 6
    n_heads: int = 4
    n_kv_heads: int = 2
    head_dim: int | None = None  # derived: d_model // n_heads
    ffn_dim: int = 768
    rope_theta: float = 1_000_000.0
    mrope_section: tuple[int, int, int] = (12, 10, 10)  # (t, h, w) frequency pairs, sums to head_dim/2
    rms_eps: float = 1e-6
    # vision tokenizer (VQ-VAE, downsampling 16)
    image_height: int = 128
    image_width: int = 256
    patch_size: int = 16
    codebook_size: int = 1024
    codebook_dim: int = 8
    vq_channels: int = 32
    vq_patchify: int = 4  # pixel-unshuffle stem: the convolutions start at 1/4 resolution (CPU cost)
    vq_channel_mult: tuple[int, ...] = (2, 4, 4)  # len-1 stride-2 downsamplings after the stem: 4 * 2**2 = 16
    vq_z_channels: int = 64
    # context and horizon
    # camera: a bird's-eye render centred on the ego, x forward to the right of the image
    camera_px_per_m: float = 4.0
    camera_ego_px: tuple[float, float] = (64.0, 64.0)  # (column, row) of the ego in a frame
    n_context_frames: int = 3  # 2 history frames + the current one
    context_frame_interval_s: float = 0.5
    n_future_frames: int = 4
    future_frame_interval_s: float = 1.0
    # actions: 40 tokens at 10 Hz over a 60x60 grid of (a_x, a_y) in [-accel_max, accel_max]
    n_action_tokens: int = 40
    action_dt: float = 0.1
    action_grid: int = 60
    accel_max: float = 4.0
    # decisions: N_lat lateral paths x N_lon speed profiles
    n_lateral: int = 20
    n_longitudinal: int = 20
    top_d: int = 16
    # the lateral path primitives: a named set of arcs (``PATH_SETS``)
    decision_paths: str = "arcs-15m"
    # the action tokens a plan may take: within this many m/s^2 of its decision's own controls, in
    # a_x and a_y at every step (``decisions.DecisionVocabulary.tube``); None: any token (the paper's)
    decision_tube_mps2: float | None = None
    # the decision query's own copy of every block (``transformer.DecisionTower``), reading the
    # context's keys and values that the backbone computed; False: the backbone's own state
    decision_tower: bool = False
    # the decision head's path term (``path_head.PathHead``): each decision scored by what lies on
    # its own path in the context frames, added to the head's logit
    decision_path_head: bool = False
    # the decision head's scene term (``scene_head.SceneHead``): the other cars and the road read off
    # the context frames, every decision's coarse trajectory judged against them (contact, time on
    # the road, TTC), added to the head's logit
    decision_scene_head: bool = False
    scene_head_layers: int = 2  # its 3 x 3 convolutions over the token grid
    # the weights of a counterfactual's risk (``risk.risk``: one per ``RISK_FEATURES``, then the
    # bias), fitted on the validation split (``training.risk``); empty: no risk reported
    risk_weights: tuple[float, ...] = ()
    # factorised position heads (ego frame, metres)
    pos_x_range: tuple[float, float] = (-2.0, 65.0)
    pos_y_range: tuple[float, float] = (-25.0, 25.0)
    pos_resolution: float = 0.02
    # ego state features: vx, vy, ax, ay, yaw_rate
    ego_state_dim: int = 5

    def __post_init__(self) -> None:
        self.mrope_section = tuple(int(s) for s in self.mrope_section)  # type: ignore[assignment]
        self.vq_channel_mult = tuple(int(m) for m in self.vq_channel_mult)
        self.camera_ego_px = tuple(float(v) for v in self.camera_ego_px)  # type: ignore[assignment]
        self.pos_x_range = tuple(float(v) for v in self.pos_x_range)  # type: ignore[assignment]
        self.pos_y_range = tuple(float(v) for v in self.pos_y_range)  # type: ignore[assignment]
        self.risk_weights = tuple(float(v) for v in self.risk_weights)
        if self.head_dim is None:
            if self.d_model % self.n_heads:
                raise ValueError(f"d_model={self.d_model} is not divisible by n_heads={self.n_heads}")
            self.head_dim = self.d_model // self.n_heads
        if self.n_heads % self.n_kv_heads:
            raise ValueError(f"n_heads={self.n_heads} is not a multiple of n_kv_heads={self.n_kv_heads}")
        if self.head_dim % 2:
            raise ValueError(f"head_dim={self.head_dim} must be even for rotary embeddings")
        if len(self.mrope_section) != 3 or sum(self.mrope_section) != self.head_dim // 2:
            raise ValueError(
                f"mrope_section={self.mrope_section} must have 3 entries summing to head_dim/2={self.head_dim // 2}"
            )
        pairs = self.head_dim // 2
        if self.mrope_section[1] > len(range(1, pairs, 3)) or self.mrope_section[2] > len(range(2, pairs, 3)):
            # interleaving gives h the pairs 1, 4, 7, ... and w the pairs 2, 5, 8, ...
            raise ValueError(f"mrope_section={self.mrope_section}: h/w sections exceed the interleaved slots")
        if self.vq_patchify * 2 ** (len(self.vq_channel_mult) - 1) != self.patch_size:
            raise ValueError(
                f"vq_patchify={self.vq_patchify} with {len(self.vq_channel_mult)} levels downsamples by "
                f"{self.vq_patchify * 2 ** (len(self.vq_channel_mult) - 1)}, but patch_size={self.patch_size}"
            )
        if self.image_height % self.patch_size or self.image_width % self.patch_size:
            raise ValueError(
                f"image {self.image_height}x{self.image_width} is not divisible by patch_size={self.patch_size}"
            )
        if self.scene_head_layers < 1:
            raise ValueError(f"scene_head_layers={self.scene_head_layers} must be at least 1")
        if self.risk_weights and len(self.risk_weights) != len(RISK_FEATURES) + 1:
            raise ValueError(
                f"risk_weights has {len(self.risk_weights)} entries: one per feature {RISK_FEATURES}, then the bias"
            )
        if self.decision_paths not in PATH_SETS:
            raise ValueError(f"decision_paths={self.decision_paths!r} is not a known path set: {sorted(PATH_SETS)}")
        if self.decision_tube_mps2 is not None and not 0.0 <= self.decision_tube_mps2 <= 2 * self.accel_max:
            raise ValueError(
                f"decision_tube_mps2={self.decision_tube_mps2} must lie in [0, {2 * self.accel_max}] (or be null)"
            )
        if self.n_action_tokens % self.n_future_frames:
            raise ValueError(
                f"n_action_tokens={self.n_action_tokens} must split evenly over n_future_frames={self.n_future_frames}"
            )
        horizon = self.n_action_tokens * self.action_dt
        if not math.isclose(self.n_future_frames * self.future_frame_interval_s, horizon, rel_tol=1e-6):
            raise ValueError(
                f"{self.n_future_frames} future frames every {self.future_frame_interval_s} s "
                f"do not cover the {horizon} s action horizon"
            )

    # derived sizes -------------------------------------------------------------
    @property
    def tokens_per_frame(self) -> int:
        return self.grid_hw[0] * self.grid_hw[1]

    @property
    def grid_hw(self) -> tuple[int, int]:
        return self.image_height // self.patch_size, self.image_width // self.patch_size

    @property
    def action_vocab(self) -> int:
        return self.action_grid * self.action_grid

    @property
    def n_decisions(self) -> int:
        return self.n_lateral * self.n_longitudinal

    @property
    def n_pos_x(self) -> int:
        return round((self.pos_x_range[1] - self.pos_x_range[0]) / self.pos_resolution)

    @property
    def n_pos_y(self) -> int:
        return round((self.pos_y_range[1] - self.pos_y_range[0]) / self.pos_resolution)

    @property
    def horizon_s(self) -> float:
        return self.n_action_tokens * self.action_dt

    @property
    def actions_per_frame(self) -> int:
        return self.n_action_tokens // self.n_future_frames

    # (de)serialisation ---------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def upgrade(cls, values: dict[str, Any], version: int) -> dict[str, Any]:
        """A config of an older format version with the fields added since (``ADDED_FIELDS``)."""
        if not isinstance(values, dict):
            return values
        out = dict(values)
        for v in range(version + 1, CONFIG_VERSION + 1):
            for name, value in ADDED_FIELDS.get(v, {}).items():
                out.setdefault(name, value)
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        """A config from its ``to_dict`` form: every field present and of its type, none unknown;
        ValueError names the field."""
        if not isinstance(values, dict):
            raise ValueError("must be an object of config fields")
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"unknown model config fields: {unknown}")
        missing = [n for n in names if n not in values]
        if missing:
            raise ValueError(f"missing model config fields: {missing}")
        for n in names:
            if not _of_type(values[n], hints[n]):
                raise ValueError(f"{n}: must be {_type_name(hints[n])}, got {values[n]!r}")
        return cls(**values)

    @classmethod
    def from_name(cls, name: str) -> ModelConfig:
        if name not in PRESETS:
            raise ValueError(f"unknown model preset {name!r}; known presets: {sorted(PRESETS)}")
        return cls(name=name, **PRESETS[name])


def _of_type(value: Any, hint: Any) -> bool:
    """Whether a JSON value fits a config field's annotation (int, float, str, optional, tuples)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_of_type(value, a) for a in args)
    if hint is type(None):
        return value is None
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_of_type(v, args[0]) for v in value)
        return len(value) == len(args) and all(_of_type(v, a) for v, a in zip(value, args, strict=True))
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    return isinstance(value, hint)


def _type_name(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args)
    if hint is type(None):
        return "null"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} ({', '.join(_type_name(a) for a in args)})"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(hint, str(hint))


PRESETS: dict[str, dict[str, Any]] = {
    # Tiny everything: unit tests.
    "test": dict(
        d_model=64,
        n_layers=2,
        n_heads=4,
        n_kv_heads=2,
        ffn_dim=128,
        mrope_section=(4, 2, 2),
        image_height=32,
        image_width=64,
        codebook_size=64,
        codebook_dim=8,
        vq_channels=8,
        vq_patchify=2,
        vq_channel_mult=(1, 1, 2, 2),
        vq_z_channels=16,
        camera_px_per_m=1.0,
        camera_ego_px=(16.0, 16.0),
        n_future_frames=2,
        future_frame_interval_s=2.0,
        action_grid=60,
        n_lateral=20,
        n_longitudinal=20,
    ),
    # The embedded default checkpoint's size.
    "tiny": dict(
        d_model=256,
        n_layers=6,
        n_heads=4,  # head_dim 64: the CPU attention kernel runs twice as fast as with 8 x 32
        n_kv_heads=2,
        ffn_dim=768,
        mrope_section=(12, 10, 10),
        image_height=128,
        image_width=256,
        codebook_size=1024,
        codebook_dim=8,
        vq_channels=32,
        vq_patchify=4,
        vq_channel_mult=(2, 4, 4),
        vq_z_channels=64,
        n_future_frames=4,
        future_frame_interval_s=1.0,
    ),
    # The paper's ~1B model (appendix "Model Structure Design", "Token Design").
    "paper-1b": dict(
        d_model=2048,
        n_layers=18,
        n_heads=16,
        n_kv_heads=8,
        ffn_dim=6144,
        mrope_section=(24, 20, 20),
        image_height=256,
        image_width=512,
        codebook_size=16384,
        codebook_dim=8,
        vq_channels=128,
        vq_patchify=1,
        vq_channel_mult=(1, 1, 2, 2, 4),
        vq_z_channels=256,
        camera_px_per_m=8.0,
        camera_ego_px=(128.0, 128.0),
        n_future_frames=8,
        future_frame_interval_s=0.5,
    ),
}
