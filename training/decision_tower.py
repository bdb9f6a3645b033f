"""The decision tower fitted to every decision's outcome (``outcomes fit --tower``).

The head alone on the backbone's frozen decision-query state does not generalise: it fits the
training states (0.87) and agrees with the oracle on 0.65 of the validation states
(``docs/experiments.md``): that state holds what the old winner-take-all labels needed. The tower
(``model_core.transformer.DecisionTower``) gives the decision query its own copy of every block,
so that it can read from the context what the outcomes need, while the backbone, its action
tokens and the world model stay as they are. It attends to the context's keys and values as the
backbone computes them; those are computed once per state (``contexts``), and a step runs one
token through the tower per state: thousands of steps over every state cost minutes on a CPU.
The tower starts as the backbone's copy and the head as the initial model's (the same decisions
as before); the validation states choose the step (``fit_tower``'s early stop).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from model_core import WorldActionModel
from model_core.inputs import context
from model_core.layouts import Special
from model_core.policy import decision_hidden
from model_core.transformer import ContextKV, DecisionTower, KVCache

from .grpo_states import State
from .train import soft_ce


def contexts(engine: WorldActionModel, states: list[State], batch: int = 32) -> Tensor:
    """Every state's context keys and values before the decision query, as the backbone computes
    them: (states, layers, 2 (k, v), kv heads, positions, head_dim), bf16 (the tower's input)."""
    L, cfg = engine.policy_layout, engine.cfg
    q = L.starts["decision_query"]
    out = torch.empty((len(states), cfg.n_layers, 2, cfg.n_kv_heads, q, cfg.head_dim), dtype=torch.bfloat16)
    with torch.inference_mode():
        for k in range(0, len(states), batch):
            ctx = context(engine, [s.scene for s in states[k : k + batch]])
            cache = decision_hidden(engine, L, ctx, use_cache=True)[1]
            for i in range(cfg.n_layers):
                out[k : k + batch, i, 0] = cache.k[i][:, :, :q].cpu()
                out[k : k + batch, i, 1] = cache.v[i][:, :, :q].cpu()
    return out


class TowerInput:
    """What the tower sees of a batch of states: the decision query's embedding, its rotary
    tables and the states' context keys and values (``contexts``)."""

    def __init__(self, engine: WorldActionModel) -> None:
        L = engine.policy_layout
        self.q = L.starts["decision_query"]
        with torch.no_grad():
            self.x = engine.special(1, Special.DECISION_QUERY).float().cpu()
            pos = L.positions()[:, self.q : self.q + 1]
            self.cos, self.sin = engine.model.backbone.rotary(pos.to(engine.device), torch.float32)
            self.cos, self.sin = self.cos.cpu(), self.sin.cpu()

    def hidden(self, tower: DecisionTower, kv: Tensor) -> Tensor:
        """The tower's state at the decision query for contexts ``kv`` (B, layers, 2, ...): (B, d)."""
        kv = kv.float()
        cache = KVCache([kv[:, i, 0] for i in range(kv.shape[1])], [kv[:, i, 1] for i in range(kv.shape[1])], self.q)
        x = self.x.expand(kv.shape[0], 1, -1)
        return tower(x, self.cos, self.sin, ContextKV(cache, self.q))[:, -1]


def initial_tower(engine: WorldActionModel) -> DecisionTower:
    """The tower a fit starts from, fp32 on the CPU: the model's own, or the backbone's copy."""
    start = engine.model.decision_tower or DecisionTower(engine.cfg).from_backbone(engine.model.backbone)
    return copy.deepcopy(start).float().cpu()


def tower_states(
    inp: TowerInput, tower: DecisionTower, kv: Tensor, rows: np.ndarray | None = None, batch: int = 256
) -> Tensor:
    """The tower's state at the decision query for the contexts ``kv`` (those of ``rows``, or
    all): (rows, d), fp32."""
    rows = np.arange(len(kv)) if rows is None else rows
    with torch.no_grad():
        return torch.cat([inp.hidden(tower, kv[rows[k : k + batch]]) for k in range(0, len(rows), batch)])


def fit_tower(
    engine: WorldActionModel,
    train: tuple[Tensor, np.ndarray, np.ndarray],
    val: tuple[Tensor, np.ndarray, np.ndarray],
    agreement: Callable[[Tensor, np.ndarray], float],
    tau: float,
    steps: int,
    lr: float,
    batch: int = 128,
    eval_every: int = 50,
    seed: int = 0,
    log=print,
) -> tuple[DecisionTower, Tensor, dict]:
    """The tower and the head (decisions, d) fitted to softmax(targets / tau) of the training
    states ``train`` = (contexts, targets, the rows to fit) by Adam on the cross-entropy, in
    batches of ``batch`` states; every ``eval_every`` steps the validation states' ``agreement``
    (``val`` = (contexts, outcomes R, the rows to judge)) is measured, and the best step's tower
    and head are returned, with the history. Rows index the contexts in place (no copy of them)."""
    kv, rows = train[0], torch.from_numpy(train[2])
    target = torch.softmax(torch.from_numpy(train[1][train[2]] / tau), -1).float()
    inp = TowerInput(engine)
    tower = initial_tower(engine).train()
    head = engine.model.decision_head.weight.detach().float().cpu().clone().requires_grad_(True)
    opt = torch.optim.Adam([*tower.parameters(), head], lr=lr)
    g = torch.Generator().manual_seed(seed)

    def val_agreement() -> float:
        return agreement(tower_states(inp, tower, val[0], val[2]) @ head.detach().T, val[1][val[2]])

    best = (val_agreement(), 0, copy.deepcopy(tower.state_dict()), head.detach().clone())
    history = [(0, None, best[0])]
    log(f"step 0: validation agreement {best[0]:.3f}")
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(rows), (batch,), generator=g)
        loss = soft_ce(inp.hidden(tower, kv[rows[idx]]) @ head.T, target[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % eval_every == 0 or step == steps:
            a = val_agreement()
            history.append((step, loss.item(), a))
            log(f"step {step}: cross-entropy {loss.item():.4f}, validation agreement {a:.3f}")
            if a > best[0]:
                best = (a, step, copy.deepcopy(tower.state_dict()), head.detach().clone())
    tower.load_state_dict(best[2])
    return tower.eval(), best[3], {"best_step": best[1], "history": history}
