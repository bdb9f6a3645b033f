"""A call's inputs, checked once and turned into tensors: scenes into a ``Context`` (frame tokens,
ego state, navigation token, velocity), action sequences into soft action tokens. Every check
raises ``InputError`` naming the field (``scenes[1].frames``, ``actions[0].trajectory`` ...); what
comes out of here the engine trusts. Every check takes the model's description (``Checks``: a
``spec.ModelSpec``, whose methods call these), not its weights; ``runs.ModelRuns.context`` turns
checked scenes into a ``Context``."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from .action_tokens import ActionTokenizer
from .calls import Actions, InputError, Scene, finite, pair
from .config import ModelConfig
from .layouts import nav_token
from .vision import check_image_size


class Checks(Protocol):
    """What the checks read of a model: its config and action tokenizer (``spec.ModelSpec``)."""

    cfg: ModelConfig
    tokenizer: ActionTokenizer


@dataclass
class Context:
    """Checked, tokenised scenes."""

    frame_tokens: Tensor  # (B, F * N) long
    ego: Tensor  # (B, 5) float32
    nav: Tensor  # (B,) long
    velocity: Tensor  # (B, 2) float64


@dataclass
class CheckedScene(Scene):
    """A ``Scene`` checked for a model (``checked_scene``): its frame tokens (F, N) or its pixels
    (F, H, W, 3) as the checked tensors (in place of what was given, not beside it), its ego state
    and navigation token; the call that runs it checks it no more."""

    state: Any = None  # velocity, acceleration, yaw rate: 5 floats
    nav: int = 0
    checked_for: ModelConfig | None = None


def checked_scene(eng: Checks, where: str, s: Scene) -> CheckedScene:
    """``s`` checked for ``eng``'s model (``InputError`` naming the field): as it is where it was
    checked for this config already."""
    if isinstance(s, CheckedScene) and s.checked_for == eng.cfg:
        return s
    if not isinstance(s, Scene):
        raise InputError(where, f"must be a Scene, got {type(s).__name__}")
    tokens, pixels = scene_tokens(eng, where, s)
    state, nav = scene_state(where, s)
    given = {f.name: getattr(s, f.name) for f in fields(Scene)} | {"frames": pixels, "frame_tokens": tokens}
    return CheckedScene(**given, state=state, nav=nav, checked_for=eng.cfg)


def scene_state(where: str, s: Scene) -> tuple[list[float], int]:
    """(velocity, acceleration, yaw rate) as 5 floats, and the navigation token."""
    values = [
        *pair(s.velocity, f"{where}.velocity"),
        *pair(s.acceleration, f"{where}.acceleration"),
        finite(s.yaw_rate, f"{where}.yaw_rate"),
    ]
    try:
        return values, nav_token(s.command)
    except ValueError as e:
        raise InputError(f"{where}.command", str(e)) from None


def scene_tokens(eng: Checks, where: str, s: Scene) -> tuple[Tensor | None, Tensor | None]:
    """(frame tokens (F, N), None) where the scene gives tokens, (None, frames (F, H, W, 3)) where
    it gives pixels (size checked; the tokenizer runs in ``ModelRuns.context``, over all pixel scenes at once)."""
    cfg = eng.cfg
    F, N = cfg.n_context_frames, cfg.tokens_per_frame
    if (s.frames is None) == (s.frame_tokens is None):
        raise InputError(where, "give exactly one of frames or frame_tokens")
    if s.frame_tokens is not None:
        t = torch.as_tensor(np.asarray(s.frame_tokens))
        if t.shape != (F, N):
            raise InputError(f"{where}.frame_tokens", f"must have shape ({F}, {N}), got {tuple(t.shape)}")
        if t.is_floating_point() or t.dtype == torch.bool:
            raise InputError(f"{where}.frame_tokens", "must be integers")
        if int(t.min()) < 0 or int(t.max()) >= cfg.codebook_size:
            raise InputError(f"{where}.frame_tokens", f"ids must lie in [0, {cfg.codebook_size})")
        return t.long(), None
    fr = torch.as_tensor(np.asarray(s.frames))
    if fr.dim() != 4 or fr.shape[0] != F or fr.shape[-1] != 3:
        raise InputError(f"{where}.frames", f"needs {F} RGB frames (oldest first), got shape {tuple(fr.shape)}")
    if fr.dtype != torch.uint8:
        raise InputError(f"{where}.frames", "must be uint8 RGB")
    try:
        check_image_size(cfg, *fr.shape[1:3])
    except ValueError as e:
        raise InputError(f"{where}.frames", str(e)) from None
    return None, fr


def action_tokens(eng: Checks, where: str, a: Actions, velocity: Tensor) -> tuple[Tensor, Tensor]:
    """An ``Actions`` -> (ids (40, 4), weights (40, 4)) soft action tokens, from ``velocity`` (2,)."""
    given = [x is not None for x in (a.trajectory, a.accelerations, a.tokens)]
    if sum(given) != 1:
        raise InputError(where, "give exactly one of trajectory, accelerations or tokens")
    n = eng.cfg.n_action_tokens
    if a.tokens is not None:
        t = torch.as_tensor(np.asarray(a.tokens))
        if t.shape != (n,) or t.is_floating_point():
            raise InputError(f"{where}.tokens", f"must be {n} integer ids")
        if int(t.min()) < 0 or int(t.max()) >= eng.cfg.action_vocab:
            raise InputError(f"{where}.tokens", f"ids must lie in [0, {eng.cfg.action_vocab})")
        ids = torch.zeros(n, 4, dtype=torch.long)
        w = torch.zeros(n, 4, dtype=torch.float64)
        ids[:, 0], w[:, 0] = t.long(), 1.0
        return ids, w
    if a.accelerations is not None:
        acc = np.asarray(a.accelerations, dtype=np.float64)
        if acc.shape != (n, 2):
            raise InputError(f"{where}.accelerations", f"must have shape ({n}, 2), got {acc.shape}")
        if not np.isfinite(acc).all():
            raise InputError(f"{where}.accelerations", "must be finite")
        return eng.tokenizer.soft_labels(torch.from_numpy(acc))
    try:
        return eng.tokenizer.encode(a.trajectory, velocity.numpy())
    except ValueError as e:
        raise InputError(f"{where}.trajectory", str(e)) from None
