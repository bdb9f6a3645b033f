"""A model's description apart from its weights (``ModelSpec``): its config, action tokenizer,
decision vocabulary, name, identity and card, the checks of a call's inputs, and what
``/v1/model`` serves. ``load_spec`` reads it from a checkpoint's config.json and manifest alone,
so a process that only checks requests and writes answers (the Ray ingress, a worker process's
parent) holds no weights; ``WorldActionModel`` is a spec with its model."""

from __future__ import annotations

import os

import torch

from . import inputs
from .action_tokens import ActionTokenizer
from .calls import (
    Actions,
    CheckedEditOptions,
    CheckedPlanOptions,
    EditOptions,
    PlanOptions,
    Scene,
    checked_options,
    pair,
)
from .checkpoint import checkpoint_hash, read_config
from .config import CONFIG_VERSION, ModelConfig
from .decisions import DecisionVocabulary
from .runtime import resolve_dtype


class ModelSpec:
    def __init__(
        self,
        cfg: ModelConfig,
        *,
        name: str = "discrete-wam",
        checkpoint_id: str = "unsaved",
        card: dict | None = None,
        device: torch.device | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        self.cfg = cfg
        self.name, self.checkpoint_id, self.card = name, checkpoint_id, card or {}
        self.tokenizer = ActionTokenizer(cfg)
        self.decisions = DecisionVocabulary(cfg)
        self._device, self._dtype = device or torch.device("cpu"), dtype or torch.float32

    @property
    def device(self) -> torch.device:
        """Where the model runs (for a spec alone: where it would, by the same settings)."""
        return self._device

    @property
    def dtype(self) -> torch.dtype:
        return self._dtype

    @property
    def weights_bytes(self) -> int:
        """The bytes of model weights this object holds: none for a spec alone."""
        return 0

    # ------------------------------------------------------------------ validation
    def check_scene(self, scene: Scene, where: str = "scene") -> inputs.CheckedScene:
        """Validate one scene without running the model; raises InputError naming the field
        (``scene.frames``, ``scene.velocity`` ...). The checked scene, given to a call, is not
        checked again."""
        return inputs.checked_scene(self, where, scene)

    def check_actions(self, actions: Actions, scene: Scene, where: str = "actions") -> None:
        """Validate an action sequence for a scene; raises InputError naming the field."""
        inputs.action_tokens(
            self, where, actions, torch.tensor(pair(scene.velocity, "scene.velocity"), dtype=torch.float64)
        )

    def check_options(
        self, o: PlanOptions | EditOptions, where: str = "options"
    ) -> CheckedPlanOptions | CheckedEditOptions:
        """Validate a plan's options or imagine's and surprise's editing options for this model;
        raises InputError naming the field. The checked options carry their scheduler, built once;
        a call given them checks them no more."""
        return checked_options(where, o, self.cfg)

    def describe(self) -> dict:
        return {
            "name": self.name,
            "checkpoint": self.checkpoint_id,
            "device": str(self.device),
            "dtype": str(self.dtype).replace("torch.", ""),
            "config": self.cfg.to_dict(),
            "config_version": CONFIG_VERSION,
            "card": self.card,
        }


def spec_fields(path: str | os.PathLike, raw: dict) -> dict:
    """The name, identity and card of a checkpoint as a spec holds them."""
    name = raw.get("card", {}).get("name") or raw.get("preset") or "discrete-wam"
    return {"name": name, "checkpoint_id": checkpoint_hash(path), "card": raw.get("card", {})}


def load_spec(path: str | os.PathLike, device: str = "cpu", dtype: str | torch.dtype = "auto") -> ModelSpec:
    """A checkpoint's ``ModelSpec`` from its config.json and manifest, without its weights; the
    device and dtype are those ``load_checkpoint`` would give it with the same arguments."""
    cfg, raw = read_config(path)
    dev = torch.device(device)
    return ModelSpec(cfg, **spec_fields(path, raw), device=dev, dtype=resolve_dtype(dtype, dev))
