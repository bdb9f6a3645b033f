"""Autoregressive action decoding: the paper's latency baseline (section 4.3, Fig. 7c).

The decoding loop is generic over a ``NextTokenModel``; the engine provides one that reruns the
whole sequence every step (no KV cache, as the paper times it) and one that prefills once and
feeds one token per step (with a KV cache).
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor


class NextTokenModel(Protocol):
    def first_logits(self) -> Tensor:
        """Logits (B, V) for the first token."""

    def next_logits(self, tokens: Tensor) -> Tensor:
        """Given all tokens so far (B, t), logits (B, V) for token t+1."""


def decode_autoregressive(model: NextTokenModel, n_tokens: int) -> tuple[Tensor, Tensor]:
    """Greedy decoding of ``n_tokens``; returns (tokens (B, n), probabilities (B, n, V))."""
    logits = model.first_logits()
    tokens, probs = [], []
    for i in range(n_tokens):
        p = torch.softmax(logits.float(), dim=-1)
        tok = p.argmax(-1)
        tokens.append(tok)
        probs.append(p)
        if i + 1 < n_tokens:
            logits = model.next_logits(torch.stack(tokens, dim=1))
    return torch.stack(tokens, dim=1), torch.stack(probs, dim=1)
