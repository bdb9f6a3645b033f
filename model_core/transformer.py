"""The backbone: a Qwen3-style decoder with interleaved multimodal rotary positions.

RMSNorm pre-norm blocks, grouped-query attention with RMSNorm on q and k (Qwen3), SwiGLU MLP,
and Qwen3-VL's interleaved MRoPE: of the head_dim/2 frequency pairs, h takes pairs 1, 4, 7, ...
(``mrope_section[1]`` of them), w takes 2, 5, 8, ... (``mrope_section[2]``), t keeps the rest.
A preallocated KV cache (as in gpt-fast) lets the engine prefill a context once and then run
edit rounds that write their own block's keys into fixed slots after it.

References: Qwen3 technical report (Yang et al., 2025); Qwen2-VL / Qwen3-VL ``get_rope_index`` and
``apply_interleaved_mrope``; gpt-fast ``model.py``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        # the sum of squares in fp32 (vector_norm converts a bf16 input to fp32 first), then two
        # passes in the activations' dtype: measured 2.5x faster than F.rms_norm on CPU, rounding
        # as Qwen3 does
        ss = torch.linalg.vector_norm(x, dim=-1, keepdim=True, dtype=torch.float32)
        scale = torch.rsqrt(ss.square() / x.shape[-1] + self.eps).to(x.dtype)
        if torch.is_grad_enabled():
            return x * scale * self.weight
        return (x * scale).mul_(self.weight)


def mrope_axis_of_pair(head_dim: int, section: tuple[int, int, int]) -> Tensor:
    """Which position axis (0=t, 1=h, 2=w) drives each of the head_dim/2 frequency pairs."""
    pairs = head_dim // 2
    axis = torch.zeros(pairs, dtype=torch.long)
    axis[1 : 3 * section[1] : 3] = 1
    axis[2 : 3 * section[2] : 3] = 2
    return axis


class MultimodalRotary(nn.Module):
    """cos/sin tables for (t, h, w) positions, interleaved as in Qwen3-VL."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.register_buffer("inv_freq", torch.empty(0), persistent=False)
        self.register_buffer("axis", torch.empty(0, dtype=torch.long), persistent=False)
        self.reset(None)

    def reset(self, device) -> None:
        hd = self.cfg.head_dim
        assert hd is not None
        inv_freq = 1.0 / (self.cfg.rope_theta ** (torch.arange(0, hd, 2, dtype=torch.float64) / hd))
        self.inv_freq = inv_freq.float().to(device)
        self.axis = mrope_axis_of_pair(hd, self.cfg.mrope_section).to(device)

    def forward(self, positions: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """positions: (3, B, T) or (3, T) integer (t, h, w). Returns cos, sin of shape (B|1, T, 1, head_dim),
        to rotate q and k in their (B, T, heads, head_dim) layout."""
        if positions.dim() == 2:
            positions = positions.unsqueeze(1)
        # pick, per frequency pair, the position of its axis: (B, T, pairs)
        pos = positions.float().permute(1, 2, 0)[..., self.axis]
        freqs = pos * self.inv_freq  # (B, T, pairs)
        emb = torch.cat([freqs, freqs], dim=-1)
        return emb.cos().to(dtype).unsqueeze(2), emb.sin().to(dtype).unsqueeze(2)


def rotate_half(x: Tensor) -> Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([-x2, x1], dim=-1)


def apply_rotary(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    return x * cos + rotate_half(x) * sin


class KVCache:
    """Preallocated keys and values for every layer: (B, n_kv_heads, capacity, head_dim).

    ``update(layer, pos, k, v)`` writes a block at ``pos`` and returns the keys/values of
    ``[0, pos + T)``. Editing rounds write the same slots again, so the context stays untouched.
    """

    def __init__(self, k: list[Tensor], v: list[Tensor], length: int = 0) -> None:
        self.k = k
        self.v = v
        self.length = length  # number of valid positions written by prefill/append

    @classmethod
    def empty(cls, cfg: ModelConfig, batch: int, capacity: int, device, dtype) -> KVCache:
        shape = (batch, cfg.n_kv_heads, capacity, cfg.head_dim)
        k = [torch.empty(shape, device=device, dtype=dtype) for _ in range(cfg.n_layers)]
        v = [torch.empty(shape, device=device, dtype=dtype) for _ in range(cfg.n_layers)]
        return cls(k, v)

    @property
    def batch(self) -> int:
        return self.k[0].shape[0]

    @property
    def capacity(self) -> int:
        return self.k[0].shape[2]

    def update(self, layer: int, pos: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        end = pos + k.shape[2]
        if end > self.capacity:
            raise ValueError(f"KV cache holds {self.capacity} positions; asked to write up to {end}")
        self.k[layer][:, :, pos:end] = k
        self.v[layer][:, :, pos:end] = v
        return self.k[layer][:, :, :end], self.v[layer][:, :, :end]

    def select(self, rows: Tensor) -> KVCache:
        """A cache whose row i is row ``rows[i]`` of this one (expand over samples); the cache
        itself when ``rows`` is the identity, so one sample per request copies nothing."""
        if len(rows) == self.batch and torch.equal(rows.cpu(), torch.arange(self.batch)):
            return self
        return KVCache(
            [k.index_select(0, rows) for k in self.k], [v.index_select(0, rows) for v in self.v], self.length
        )


class ContextKV:
    """The keys and values of a cache's first ``length`` positions, read and never written: a
    block run against it attends to them and to its own keys and values, appended after. A second
    set of weights (``DecisionTower``) reads a prefill the backbone made without changing what
    the backbone's later rounds see."""

    def __init__(self, cache: KVCache, length: int) -> None:
        self.k, self.v, self.length = cache.k, cache.v, length

    def update(self, layer: int, pos: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        if pos != self.length:
            raise ValueError(f"a block after a context of {self.length} positions runs at {self.length}, not {pos}")
        n = self.length
        return torch.cat([self.k[layer][:, :, :n], k], dim=2), torch.cat([self.v[layer][:, :, :n], v], dim=2)


class Attention(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        hd = cfg.head_dim
        assert hd is not None
        self.n_heads, self.n_kv_heads, self.head_dim = cfg.n_heads, cfg.n_kv_heads, hd
        # q, k and v projections in one matmul: rows [q | k | v]
        self.wqkv = nn.Linear(cfg.d_model, (cfg.n_heads + 2 * cfg.n_kv_heads) * hd, bias=False)
        self.wo = nn.Linear(cfg.n_heads * hd, cfg.d_model, bias=False)
        self.q_norm = RMSNorm(hd, cfg.rms_eps)
        self.k_norm = RMSNorm(hd, cfg.rms_eps)

    def forward(
        self,
        x: Tensor,
        cos: Tensor,
        sin: Tensor,
        mask: Tensor | None,
        cache: KVCache | ContextKV | None,
        layer: int,
        cache_pos: int,
    ) -> Tensor:
        B, T, _ = x.shape
        H, Hkv, hd = self.n_heads, self.n_kv_heads, self.head_dim
        q, k, v = self.wqkv(x).view(B, T, H + 2 * Hkv, hd).split([H, Hkv, Hkv], dim=2)  # (B, T, heads, hd)
        q = apply_rotary(self.q_norm(q), cos, sin).transpose(1, 2)  # (B, H, T, hd)
        k = apply_rotary(self.k_norm(k), cos, sin).transpose(1, 2)  # (B, Hkv, T, hd)
        v = v.transpose(1, 2)
        if cache is not None:
            k, v = cache.update(layer, cache_pos, k, v)  # (B, Hkv, cache_pos + T, hd)
        causal = isinstance(mask, str)  # "causal": a square lower-triangular mask, done by the kernel
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=None if causal else mask, is_causal=causal, enable_gqa=H != Hkv
        )
        return self.wo(out.transpose(1, 2).reshape(B, T, self.n_heads * self.head_dim))


class SwiGLU(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        # gate and up projections in one matmul: rows [gate | up]
        self.w_gate_up = nn.Linear(cfg.d_model, 2 * cfg.ffn_dim, bias=False)
        self.w_down = nn.Linear(cfg.ffn_dim, cfg.d_model, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        gate, up = self.w_gate_up(x).chunk(2, dim=-1)
        return self.w_down(F.silu(gate) * up)


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.attn_norm = RMSNorm(cfg.d_model, cfg.rms_eps)
        self.attn = Attention(cfg)
        self.mlp_norm = RMSNorm(cfg.d_model, cfg.rms_eps)
        self.mlp = SwiGLU(cfg)

    def forward(self, x, cos, sin, mask, cache, layer, cache_pos) -> Tensor:
        x = x + self.attn(self.attn_norm(x), cos, sin, mask, cache, layer, cache_pos)
        return x + self.mlp(self.mlp_norm(x))


def _is_causal(mask: Tensor) -> bool:
    n = mask.shape[-1]
    return bool(torch.equal(mask, torch.ones(n, n, dtype=torch.bool, device=mask.device).tril()))


class Transformer(nn.Module):
    """Decoder stack over embeddings; returns final-normed hidden states."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.rotary = MultimodalRotary(cfg)
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = RMSNorm(cfg.d_model, cfg.rms_eps)

    def forward(
        self,
        x: Tensor,
        positions: Tensor,
        mask: Tensor | None = None,
        cache: KVCache | None = None,
        cache_pos: int = 0,
    ) -> Tensor:
        """x: (B, T, d); positions: (3, [B,] T); mask: bool (T, Tk) or (B, 1, T, Tk), True = may attend,
        where Tk = cache_pos + T with a cache and T without. ``mask=None`` means full attention; a
        square lower-triangular mask over the whole key range runs as the kernel's causal mode."""
        cos, sin = self.rotary(positions, x.dtype)
        if mask is not None:
            if mask.dim() == 2:
                mask = mask[None, None]
            if mask.shape[-2] == mask.shape[-1] and mask.shape[0] == 1 and _is_causal(mask[0, 0]):
                mask = "causal"  # type: ignore[assignment]
        for i, layer in enumerate(self.layers):
            x = layer(x, cos, sin, mask, cache, i, cache_pos)
        return self.norm(x)


class DecisionTower(nn.Module):
    """The decision query's own blocks (``ModelConfig.decision_tower``): the query runs through
    a copy of every block of the backbone, attending at each layer to the context's keys and
    values as the backbone computed them (``ContextKV``) and to its own. The decision head reads
    its state; the backbone's own state at the query, which the action tokens attend to, is
    unchanged. Its cost is one token's pass against the prefill. Initialised as the backbone's
    copy (``from_backbone``) it gives the backbone's own state."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = RMSNorm(cfg.d_model, cfg.rms_eps)

    def from_backbone(self, backbone: Transformer) -> DecisionTower:
        self.load_state_dict({k: v for k, v in backbone.state_dict().items() if k.startswith(("layers.", "norm."))})
        return self

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, context: ContextKV) -> Tensor:
        """x: (B, T, d) the query's embeddings; cos, sin: its rotary tables; returns the
        final-normed hidden states (B, T, d)."""
        for i, layer in enumerate(self.layers):
            x = layer(x, cos, sin, None, context, i, context.length)
        return self.norm(x)
