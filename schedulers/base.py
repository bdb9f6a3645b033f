"""The scheduler protocol shared by every editing scheduler (paper 4.3).

Each round the engine hands a scheduler this round's predicted distributions over the edited
block, the previous round's, the current tokens and the candidate tokens it drew (argmax, or a
sample at a temperature); the scheduler returns the new tokens, the accept mask and round
statistics. Round 1 accepts every token: the input block is noise, there is nothing to keep.
Entropies are normalised by log(V); Jensen-Shannon divergences are in bits, so in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import torch
from torch import Tensor


@dataclass
class RoundInput:
    round_index: int  # 1-based
    probs: Tensor  # (B, N, V) fp32, this round's predictions
    candidates: Tensor  # (B, N) long, the token each position would take if accepted
    tokens: Tensor  # (B, N) long, the block's tokens going into this round
    prev_probs: Tensor | None  # (B, N, V) fp32, last round's predictions; None in round 1


@dataclass
class RoundStats:
    round_index: int
    accept_ratio: float
    accepted_confidence: float | None  # mean candidate probability of accepted tokens
    rejected_confidence: float | None
    mean_normalized_entropy: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class RoundOutput:
    tokens: Tensor  # (B, N)
    accept: Tensor  # (B, N) bool
    stats: list[RoundStats]  # one per row


def normalized_entropy(probs: Tensor) -> Tensor:
    """(..., V) -> (...,) entropy / log V, in [0, 1]."""
    p = probs.clamp_min(1e-30)
    return -(probs * p.log()).sum(-1) / math.log(probs.shape[-1])


def js_divergence(p: Tensor, q: Tensor) -> Tensor:
    """(..., V) x (..., V) -> (...,) Jensen-Shannon divergence in bits."""
    m = 0.5 * (p + q)
    lm = m.clamp_min(1e-30).log()
    kl_p = (p * (p.clamp_min(1e-30).log() - lm)).sum(-1)
    kl_q = (q * (q.clamp_min(1e-30).log() - lm)).sum(-1)
    return (0.5 * (kl_p + kl_q) / math.log(2)).clamp(0.0, 1.0)


def row_stats(round_index: int, confidence: Tensor, accept: Tensor, entropy: Tensor) -> list[RoundStats]:
    """Per-row statistics of one round, computed for all rows at once."""
    n = accept.shape[-1]
    acc = accept.float()
    n_acc = acc.sum(-1)
    conf_acc = (confidence * acc).sum(-1) / n_acc.clamp_min(1)
    conf_rej = (confidence * (1 - acc)).sum(-1) / (n - n_acc).clamp_min(1)
    table = torch.stack([n_acc, conf_acc, conf_rej, entropy.mean(-1)], dim=-1).tolist()
    return [
        RoundStats(
            round_index=round_index,
            accept_ratio=k / n,
            accepted_confidence=ca if k > 0 else None,
            rejected_confidence=cr if k < n else None,
            mean_normalized_entropy=h,
        )
        for k, ca, cr, h in table
    ]


@dataclass
class Scheduler:
    """Base class: subclasses set ``name`` and implement ``accept``; parameters are dataclass
    fields with defaults, their bounds in ``bounds`` (inclusive)."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    bounds: ClassVar[dict[str, tuple[float, float]]] = {}
    state: dict[str, Tensor] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "state":
                continue
            value = getattr(self, f.name)
            lo, hi = self.bounds.get(f.name, (-math.inf, math.inf))
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{self.name}.{f.name} must be a finite number, got {value!r}")
            if f.type in ("int", int) and int(value) != value:
                raise ValueError(f"{self.name}.{f.name} must be an integer, got {value!r}")
            if not lo <= value <= hi:
                raise ValueError(f"{self.name}.{f.name} must lie in [{lo}, {hi}], got {value}")

    @classmethod
    def parameters(cls) -> dict[str, dict[str, Any]]:
        """Parameter schema: name -> {type, default, minimum, maximum}."""
        out = {}
        for f in fields(cls):
            if f.name == "state":
                continue
            lo, hi = cls.bounds.get(f.name, (None, None))
            out[f.name] = {
                "type": "integer" if f.type in ("int", int) else "number",
                "default": f.default,
                "minimum": lo,
                "maximum": hi,
            }
        return out

    def accept(self, rin: RoundInput, entropy: Tensor, confidence: Tensor) -> Tensor:
        raise NotImplementedError

    def step(self, rin: RoundInput) -> RoundOutput:
        entropy = normalized_entropy(rin.probs)
        confidence = rin.probs.gather(-1, rin.candidates[..., None]).squeeze(-1)
        if rin.round_index == 1:
            accept = torch.ones_like(rin.tokens, dtype=torch.bool)
            self.on_first_round(rin)
        else:
            accept = self.accept(rin, entropy, confidence)
        tokens = torch.where(accept, rin.candidates, rin.tokens)
        return RoundOutput(tokens, accept, row_stats(rin.round_index, confidence, accept, entropy))

    def on_first_round(self, rin: RoundInput) -> None:
        """Hook for schedulers with state."""
