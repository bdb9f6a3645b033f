"""Discrete-WAM: embeddings for every token stream, the shared backbone and the task heads.

Streams (``layouts.Kind``): special tokens (task, decision query, navigation command), visual
tokens (VQ ids), action tokens (acceleration prototypes; an action position may also hold a
soft mixture of up to four prototypes, the exact representation of a continuous acceleration),
decision tokens and the ego state (vx, vy, ax, ay, yaw rate) through a small MLP.
Heads are applied only where the caller asks for logits.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig
from .layouts import N_SPECIAL, Kind
from .path_head import PathHead
from .scene_head import SceneHead
from .transformer import ContextKV, DecisionTower, KVCache, Transformer
from .vision import VQVAE

# rough scales of the ego-state features so the MLP sees O(1) inputs
EGO_SCALE = (20.0, 2.0, 2.0, 2.0, 0.5)


class DiscreteWAM(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.special_embed = nn.Embedding(N_SPECIAL, d)
        self.vision_embed = nn.Embedding(cfg.codebook_size, d)
        self.action_embed = nn.Embedding(cfg.action_vocab, d)
        self.decision_embed = nn.Embedding(cfg.n_decisions, d)
        self.ego_mlp = nn.Sequential(nn.Linear(cfg.ego_state_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.backbone = Transformer(cfg)
        self.decision_tower = DecisionTower(cfg) if cfg.decision_tower else None
        self.path_head = PathHead(cfg) if cfg.decision_path_head else None
        self.scene_head = SceneHead(cfg) if cfg.decision_scene_head else None
        self.vision_head = nn.Linear(d, cfg.codebook_size, bias=False)
        self.action_head = nn.Linear(d, cfg.action_vocab, bias=False)
        self.decision_head = nn.Linear(d, cfg.n_decisions, bias=False)
        self.pos_x_head = nn.Linear(d, cfg.n_pos_x, bias=False)
        self.pos_y_head = nn.Linear(d, cfg.n_pos_y, bias=False)
        self.special_head = nn.Linear(d, N_SPECIAL, bias=False)
        self.vq = VQVAE(cfg)
        self.register_buffer("ego_scale", torch.tensor(EGO_SCALE[: cfg.ego_state_dim]), persistent=False)

    def init_weights(self, seed: int = 0) -> None:
        init_parameters(self, seed, self.cfg.n_layers)

    def reset_buffers(self) -> None:
        """Rebuild the non-persistent fp32 buffers (rotary tables, ego scales) on the weights'
        device: after meta-device loading and after any dtype cast."""
        device = self.action_head.weight.device
        self.backbone.rotary.reset(device)
        self.ego_scale = torch.tensor(EGO_SCALE[: self.cfg.ego_state_dim], device=device)

    def cast(self, device: str | torch.device, dtype: torch.dtype) -> DiscreteWAM:
        self.to(device=device, dtype=dtype)
        self.reset_buffers()
        return self

    # ------------------------------------------------------------------ embedding
    def embed_ego(self, ego: Tensor) -> Tensor:
        """ego (B, ego_state_dim) -> (B, 1, d)."""
        return self.ego_mlp((ego.float() / self.ego_scale.to(ego.device)).to(self.ego_mlp[0].weight.dtype))[:, None]

    def embed_actions(self, ids: Tensor, weights: Tensor | None = None) -> Tensor:
        """ids (B, L) hard tokens, or ids (B, L, 4) with weights (B, L, 4) soft mixtures -> (B, L, d)."""
        if weights is None:
            return self.action_embed(ids)
        return torch.einsum("blk,blkd->bld", weights.to(self.action_embed.weight.dtype), self.action_embed(ids))

    def embed(self, kind: Kind, payload) -> Tensor:
        if kind == Kind.SPECIAL:
            return self.special_embed(payload)
        if kind == Kind.VISION:
            return self.vision_embed(payload)
        if kind == Kind.DECISION:
            return self.decision_embed(payload)
        if kind == Kind.EGO:
            return self.embed_ego(payload)
        if kind == Kind.ACTION:
            return self.embed_actions(*payload) if isinstance(payload, tuple) else self.embed_actions(payload)
        raise ValueError(f"unknown token kind {kind}")

    def embed_segments(self, layout, payloads: dict, first: str | None = None, last: str | None = None) -> Tensor:
        """Embeddings of the layout's segments ``first``..``last`` (default: all), from
        ``payloads[segment name]`` as ``embed`` takes them: (B, T, d)."""
        names = [seg.name for seg in layout.segments]
        i = names.index(first) if first else 0
        j = names.index(last) + 1 if last else len(names)
        return torch.cat([self.embed(seg.kind, payloads[seg.name]) for seg in layout.segments[i:j]], dim=1)

    # ------------------------------------------------------------------ running
    def hidden(
        self,
        x: Tensor,
        positions: Tensor,
        mask: Tensor | None = None,
        cache: KVCache | None = None,
        cache_pos: int = 0,
    ) -> Tensor:
        return self.backbone(x, positions, mask, cache, cache_pos)

    def tower_hidden(self, x: Tensor, positions: Tensor, context: ContextKV) -> Tensor:
        """The decision tower's hidden states of embeddings ``x`` at ``positions`` (3, T) after
        the context (``DecisionTower``)."""
        if self.decision_tower is None:
            raise AssertionError("this model has no decision tower (ModelConfig.decision_tower)")
        cos, sin = self.backbone.rotary(positions, x.dtype)
        return self.decision_tower(x, cos, sin, context)

    @staticmethod
    def logits(head: nn.Linear, h: Tensor) -> Tensor:
        """Head logits in fp32 (softmax and KL downstream are fp32 whatever the weights' dtype)."""
        return F.linear(h, head.weight).float()


def init_parameters(module: nn.Module, seed: int, n_layers: int) -> None:
    """Norm gains 1, biases 0, convolutions He-normal, linear/embedding weights N(0, 0.02) with the
    residual projections scaled by 1/sqrt(2 n_layers) (GPT-2)."""
    g = torch.Generator().manual_seed(seed)
    for name, p in module.named_parameters():
        if p.dim() == 1:
            p.data.fill_(0.0 if name.endswith("bias") else 1.0)
        elif p.dim() == 4:
            p.data.copy_(torch.randn(p.shape, generator=g) * (2.0 / p[0].numel()) ** 0.5)
        else:
            residual = name.endswith(("wo.weight", "w_down.weight"))
            std = 0.02 / (2 * n_layers) ** 0.5 if residual else 0.02
            p.data.copy_(torch.randn(p.shape, generator=g) * std)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def build_model(
    cfg: ModelConfig, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32, seed: int = 0
) -> DiscreteWAM:
    """Build a model; on ``device="meta"`` no memory is allocated (for counting or loading)."""
    device = torch.device(device)
    with torch.device(device):
        model = DiscreteWAM(cfg)
    if device.type != "meta":
        model.init_weights(seed)
        model.cast(device, dtype)
    return model.eval()
