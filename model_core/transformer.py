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
        # statistics in fp32 whatever the activations' dtype
        xf = x.float()
        xf = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return xf.to(x.dtype) * self.weight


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
        """positions: (3, B, T) or (3, T) integer (t, h, w). Returns cos, sin of shape (B|1, 1, T, head_dim)."""
        if positions.dim() == 2:
            positions = positions.unsqueeze(1)
        # pick, per frequency pair, the position of its axis: (B, T, pairs)
        pos = positions.float().permute(1, 2, 0)[..., self.axis]
        freqs = pos * self.inv_freq  # (B, T, pairs)
        emb = torch.cat([freqs, freqs], dim=-1)
        return emb.cos().to(dtype).unsqueeze(1), emb.sin().to(dtype).unsqueeze(1)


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
        """A new cache whose row i is row ``rows[i]`` of this one (expand over samples)."""
        return KVCache(
            [k.index_select(0, rows) for k in self.k], [v.index_select(0, rows) for v in self.v], self.length
        )


class Attention(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        hd = cfg.head_dim
        assert hd is not None
        self.n_heads, self.n_kv_heads, self.head_dim = cfg.n_heads, cfg.n_kv_heads, hd
        self.wq = nn.Linear(cfg.d_model, cfg.n_heads * hd, bias=False)
        self.wk = nn.Linear(cfg.d_model, cfg.n_kv_heads * hd, bias=False)
        self.wv = nn.Linear(cfg.d_model, cfg.n_kv_heads * hd, bias=False)
        self.wo = nn.Linear(cfg.n_heads * hd, cfg.d_model, bias=False)
        self.q_norm = RMSNorm(hd, cfg.rms_eps)
        self.k_norm = RMSNorm(hd, cfg.rms_eps)

    def forward(
        self,
        x: Tensor,
        cos: Tensor,
        sin: Tensor,
        mask: Tensor | None,
        cache: KVCache | None,
        layer: int,
        cache_pos: int,
    ) -> Tensor:
        B, T, _ = x.shape
        q = self.q_norm(self.wq(x).view(B, T, self.n_heads, self.head_dim)).transpose(1, 2)  # (B, H, T, hd)
        k = self.k_norm(self.wk(x).view(B, T, self.n_kv_heads, self.head_dim)).transpose(1, 2)
        v = self.wv(x).view(B, T, self.n_kv_heads, self.head_dim).transpose(1, 2)
        q, k = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin)
        if cache is not None:
            k, v = cache.update(layer, cache_pos, k, v)  # (B, Hkv, cache_pos + T, hd)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=self.n_heads != self.n_kv_heads)
        return self.wo(out.transpose(1, 2).reshape(B, T, self.n_heads * self.head_dim))


class SwiGLU(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.w_gate = nn.Linear(cfg.d_model, cfg.ffn_dim, bias=False)
        self.w_up = nn.Linear(cfg.d_model, cfg.ffn_dim, bias=False)
        self.w_down = nn.Linear(cfg.ffn_dim, cfg.d_model, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.w_down(F.silu(self.w_gate(x)) * self.w_up(x))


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
        where Tk = cache_pos + T with a cache and T without. ``mask=None`` means full attention."""
        cos, sin = self.rotary(positions, x.dtype)
        if mask is not None and mask.dim() == 2:
            mask = mask[None, None]
        for i, layer in enumerate(self.layers):
            x = layer(x, cos, sin, mask, cache, i, cache_pos)
        return self.norm(x)
