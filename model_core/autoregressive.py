"""The paper's autoregressive latency baseline: the same model decoding its 40 action tokens one
at a time under a causal action mask, with or without a KV cache; with a decision tube
(``ModelConfig.decision_tube_mps2``) each token stays within it, as in ``policy.plan``."""

from __future__ import annotations

import numpy as np
import torch

from schedulers import decode_autoregressive

from .calls import Scene
from .engine import WorldActionModel
from .layouts import Kind
from .policy import decision_prefix, decision_tube


def plan_autoregressive(engine: WorldActionModel, scenes: list[Scene], use_cache: bool = True) -> list[np.ndarray]:
    """The paper's AR latency baseline: argmax decision, then 40 action tokens one at a time
    under a causal action mask; with the KV cache (one token per step) or without it (the
    whole sequence rerun every step, as the paper times it). Returns poses (40, 3) per scene."""
    runs = engine.runs
    ctx = runs.context(scenes)
    L = runs.policy_ar_layout
    with torch.inference_mode():
        x_ctx, cache, dprobs = decision_prefix(runs, L, ctx)
        dec = dprobs.argmax(-1)
        x_dec = runs.model.embed(Kind.DECISION, dec[:, None])
        a0 = L.starts["actions"]
        outside = None  # (B, 40, V) -inf outside each row's tube
        if runs.cfg.decision_tube_mps2 is not None:
            lo, hi = decision_tube(runs, ctx.velocity, dec.tolist())
            allowed = runs.tokenizer.tube_mask(lo, hi).to(runs.device)
            outside = torch.zeros(allowed.shape, device=runs.device).masked_fill_(allowed == 0, float("-inf"))

        def in_tube(logits, t: int):
            return logits if outside is None else logits + outside[:, t]

        class Cached:
            def first_logits(self):
                hd = runs.run(L, x_dec, "decision", "decision", cache)
                return in_tube(runs.model.logits(runs.model.action_head, hd[:, -1]), 0)

            def next_logits(self, toks):
                t = toks.shape[1] - 1
                x = runs.model.embed(Kind.ACTION, toks[:, -1:])
                pos = L.positions()[:, a0 + t : a0 + t + 1].to(runs.device)
                hd = runs.model.hidden(x, pos, None, cache, a0 + t)
                return in_tube(runs.model.logits(runs.model.action_head, hd[:, -1]), t + 1)

        class Uncached:
            def first_logits(self):
                hd = runs.run(L, torch.cat([x_ctx, x_dec], 1), "task", "decision", None)
                return in_tube(runs.model.logits(runs.model.action_head, hd[:, -1]), 0)

            def next_logits(self, toks):
                x = torch.cat([x_ctx, x_dec, runs.model.embed(Kind.ACTION, toks)], 1)
                end = a0 + toks.shape[1]
                mask = L.mask()[:end, :end].to(runs.device)
                hd = runs.model.hidden(x, L.positions()[:, :end].to(runs.device), mask)
                return in_tube(runs.model.logits(runs.model.action_head, hd[:, -1]), toks.shape[1])

        tokens, probs = decode_autoregressive(Cached() if use_cache else Uncached(), runs.cfg.n_action_tokens)
        acc = runs.tokenizer.expectation(probs.cpu())
        poses = runs.tokenizer.integrate(acc, ctx.velocity)
    return [p.numpy() for p in poses]
