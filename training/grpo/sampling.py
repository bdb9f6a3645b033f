"""GRPO's groups and their reward: plans per state under its argmax decision (``plan_groups``),
scored against the state's future (``rewards``)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from model_core import PlanOptions, WorldActionModel

from ..scoring import score
from .states import State


def plan_groups(engine: WorldActionModel, states: list[State], c, seed: int):
    """G plans per state from the engine's planner (``c``: the run's ``GRPOConfig``); returns
    (decisions (S, G), tokens (S, G, 40), poses (S, G, 40, 3)) where poses integrate the final
    tokens from the state's velocity."""
    opts = [
        PlanOptions(
            rounds=c.rounds,
            n_samples=c.group,
            temperature=c.temperature,
            seed=seed * 1000 + i,
        )
        for i in range(len(states))
    ]
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        results = engine.plan([s.scene for s in states], opts)
    decisions = torch.tensor([[x.decision_index for x in r.samples] for r in results])
    tokens = torch.tensor(np.stack([[x.action_tokens for x in r.samples] for r in results])).long()
    if c.expert:  # under the group's decision
        tokens[:, -1] = torch.as_tensor(np.stack([s.expert for s in states])).long()
    return decisions, tokens, token_poses(engine, tokens, states)


def token_poses(engine: WorldActionModel, tokens: Tensor, states: list[State]) -> np.ndarray:
    """(S, G, 40) action tokens -> (S, G, 40, 3) poses integrated from each state's velocity."""
    S, G, H = tokens.shape
    tok = engine.tokenizer
    vel = torch.tensor(np.stack([s.velocity for s in states]), dtype=torch.float64).repeat_interleave(G, 0)
    return tok.integrate(tok.prototypes[tokens.reshape(-1, H)], vel).reshape(S, G, H, 3).numpy()


def rewards(states: list[State], poses: np.ndarray, penalty: float = 0.0) -> Tensor:
    """PDMS of each plan (S, G) against its state, minus ``penalty`` per collision and per leaving
    the road."""
    subs = [score(p, s.scoring) for s, p in zip(states, poses, strict=True)]
    out = [sub["pdms"] - penalty * ((1 - sub["nc"]) + (1 - sub["dac"])) for sub in subs]
    return torch.tensor(np.stack(out), dtype=torch.float32)
