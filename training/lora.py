"""LoRA (Hu et al., 2021) on the backbone's projections, as stage 3 and GRPO train it: rank 16,
alpha 32, on every attention and MLP projection; the output heads train in full beside it. The
checkpoint keeps the base weights and the adapter (``model_core.checkpoint`` merges it at load)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model_core.model import DiscreteWAM

LORA_RANK, LORA_ALPHA = 16, 32
LORA_TARGETS = ("wqkv", "wo", "w_gate_up", "w_down")
ADAPTER_CONFIG = {"rank": LORA_RANK, "alpha": LORA_ALPHA, "targets": list(LORA_TARGETS)}  # as saved beside it


class LoRALinear(nn.Module):
    def __init__(self, base: nn.Linear, rank: int, alpha: float, gen: torch.Generator) -> None:
        super().__init__()
        self.base = base
        self.scale = alpha / rank
        self.lora_A = nn.Parameter(torch.randn(rank, base.in_features, generator=gen) / math.sqrt(base.in_features))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, rank))

    def forward(self, x: Tensor) -> Tensor:
        return self.base(x) + F.linear(F.linear(x, self.lora_A), self.lora_B) * self.scale


def policy_heads(model: DiscreteWAM) -> tuple[nn.Linear, ...]:
    """The output heads stage 3 trains in full beside its adapters."""
    return model.action_head, model.decision_head, model.pos_x_head, model.pos_y_head, model.special_head


def add_lora(model: DiscreteWAM, seed: int) -> dict[str, LoRALinear]:
    """Freeze the backbone and wrap its projections with adapters; the heads stay trainable."""
    gen = torch.Generator().manual_seed(seed)
    for p in model.parameters():
        p.requires_grad_(False)
    for head in policy_heads(model):
        head.weight.requires_grad_(True)
    wrapped = {}
    for name, module in list(model.backbone.named_modules()):
        for attr in LORA_TARGETS:
            lin = getattr(module, attr, None)
            if isinstance(lin, nn.Linear):
                lora = LoRALinear(lin, LORA_RANK, LORA_ALPHA, gen)
                setattr(module, attr, lora)
                wrapped[f"backbone.{name}.{attr}.weight"] = lora
    return wrapped


def remove_lora(model: DiscreteWAM, wrapped: dict[str, LoRALinear]) -> dict[str, Tensor]:
    """Put the base layers back; returns the adapter tensors for ``save_checkpoint``."""
    adapter = {}
    for name, lora in wrapped.items():
        parent = model.get_submodule(name.rsplit(".", 2)[0])
        setattr(parent, name.rsplit(".", 2)[1], lora.base)
        adapter[f"{name}.lora_A"] = lora.lora_A.detach().clone()
        adapter[f"{name}.lora_B"] = lora.lora_B.detach().clone()
    return adapter


def add_lora_back(model, wrapped: dict) -> dict:
    """Re-install adapters removed by ``remove_lora`` (after an export mid-run)."""
    for name, lora in wrapped.items():
        parent = model.get_submodule(name.rsplit(".", 2)[0])
        setattr(parent, name.rsplit(".", 2)[1], lora)
    return wrapped
