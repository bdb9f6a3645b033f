"""Decision heads fitted to every decision's outcome beyond the linear head (``outcomes fit``):
a decision tower (``--tower``) or the head's path term (``--path-head``).

The head alone on the backbone's frozen decision-query state does not generalise: it fits the
training states (0.87) and agrees with the oracle on 0.65 of the validation states, with twice
the states as well (``docs/experiments.md``).
- The tower (``model_core.transformer.DecisionTower``) gives the decision query its own copy of
  every block, reading the context's keys and values as the backbone computes them (computed
  once per state, ``contexts``); a step runs one token through it per state.
- The path term (``model_core.path_head.PathHead``) reads the context frames' token embeddings at
  the points of each decision's own path (``encodings``, computed once per state, and
  ``state_points``).
The backbone, its action tokens and the world model stay as they are. Both start where the
initial model is (the tower as the backbone's copy, the path term at zero) and are fitted with
the head's rows by Adam in batches of states; the validation states' agreement (or the served
pick's mean outcome) chooses the step (``fit_early_stopped``).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model_core import WorldActionModel
from model_core.decisions import DecisionVocabulary
from model_core.layouts import Special
from model_core.path_head import PathHead, decision_poses, frame_grid, path_points
from model_core.policy import decision_hidden
from model_core.scene_head import SceneHead
from model_core.transformer import ContextKV, DecisionTower, KVCache

from .grpo.states import State
from .train import soft_ce

# a batch's logits from (the module being fitted, the head's rows, the rows of the states)
Logits = Callable[[nn.Module, Tensor, np.ndarray], Tensor]


def expected_outcome_loss(logits: Tensor, R: Tensor, tau: float) -> Tensor:
    """-(E_p[R] + tau H(p)) per state, averaged: the decision-level objective itself, with the whole
    vocabulary as the group (its gradient p(d) (A(d) - E_p[A]), A = R - tau log p, reaches every
    decision; ``FitConfig.objective`` "reward"). Per state its optimum is the cross-entropy's,
    softmax(R / tau); over states that look alike it is softmax(E[R | what they show] / tau), the
    decision best on average, where the cross-entropy fits the mean of their targets, the decision
    most often best (which may collide in the others). Decisions a fixed term rules out (p near 0)
    cost it nothing, where the cross-entropy pulls their logits up wherever R is not 0."""
    logp = F.log_softmax(logits.float(), -1)
    return -(logp.exp() * (R - tau * logp)).sum(-1).mean()


OBJECTIVES = ("ce", "reward")  # cross-entropy to softmax(R / tau), or ``expected_outcome_loss``


def fit_early_stopped(
    engine: WorldActionModel,
    module: nn.Module,
    train: tuple[Logits, np.ndarray, np.ndarray],
    val: tuple[Logits, np.ndarray, np.ndarray],
    measure: Callable[[Tensor, np.ndarray], float],
    tau: float,
    steps: int,
    lr: float,
    batch: int = 128,
    objective: str = "ce",
    eval_every: int = 50,
    seed: int = 0,
    log=print,
) -> tuple[nn.Module, Tensor, dict]:
    """``module`` and the head's rows (decisions, d, from the engine's head) fitted to the targets
    of the training rows (``train`` = (their logits, the targets of every state, the rows to fit))
    by Adam, ``batch`` states a step, on the cross-entropy to softmax(targets / tau) or, with
    ``objective`` "reward", on ``expected_outcome_loss``; every ``eval_every`` steps the validation
    rows (``val`` = (their logits, the outcomes R of every state, the rows to judge)) are judged by
    ``measure`` (logits, R; higher is better: ``outcomes.agreement`` or ``outcomes.served_score``),
    and the best step's module and head are returned with the history."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    logits, targets, rows = train
    R = torch.from_numpy(targets[rows]).float()
    target = torch.softmax(R / tau, -1)
    head = engine.model.decision_head.weight.detach().float().cpu().clone().requires_grad_(True)
    opt = torch.optim.Adam([*module.parameters(), head], lr=lr)
    g = torch.Generator().manual_seed(seed)

    def judged() -> float:
        return measure(all_logits(module, head.detach(), val[0], val[2]), val[1][val[2]])

    best = (judged(), 0, copy.deepcopy(module.state_dict()), head.detach().clone())
    history = [(0, None, best[0])]
    log(f"step 0: validation {measure.__name__} {best[0]:.3f}")
    for step in range(1, steps + 1):
        j = torch.randint(0, len(rows), (batch,), generator=g).numpy()
        z = logits(module, head, rows[j])
        loss = soft_ce(z, target[j]) if objective == "ce" else expected_outcome_loss(z, R[j], tau)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % eval_every == 0 or step == steps:
            a = judged()
            history.append((step, loss.item(), a))
            log(f"step {step}: loss {loss.item():.4f}, validation {measure.__name__} {a:.3f}")
            if a > best[0]:
                best = (a, step, copy.deepcopy(module.state_dict()), head.detach().clone())
    module.load_state_dict(best[2])
    return module.eval(), best[3], {"best_step": best[1], "history": history}


# ----------------------------------------------------------------------------- the tower
def contexts(engine: WorldActionModel, states: list[State], batch: int = 32) -> Tensor:
    """Every state's context keys and values before the decision query, as the backbone computes
    them: (states, layers, 2 (k, v), kv heads, positions, head_dim), bf16 (the tower's input)."""
    L, cfg = engine.runs.policy_layout, engine.cfg
    q = L.starts["decision_query"]
    out = torch.empty((len(states), cfg.n_layers, 2, cfg.n_kv_heads, q, cfg.head_dim), dtype=torch.bfloat16)
    with torch.inference_mode():
        for k in range(0, len(states), batch):
            ctx = engine.runs.context([s.scene for s in states[k : k + batch]])
            cache = decision_hidden(engine.runs, L, ctx, use_cache=True)[1]
            for i in range(cfg.n_layers):
                out[k : k + batch, i, 0] = cache.k[i][:, :, :q].cpu()
                out[k : k + batch, i, 1] = cache.v[i][:, :, :q].cpu()
    return out


class TowerInput:
    """What the tower sees of a batch of states: the decision query's embedding, its rotary
    tables and the states' context keys and values (``contexts``)."""

    def __init__(self, engine: WorldActionModel) -> None:
        L = engine.runs.policy_layout
        self.q = L.starts["decision_query"]
        with torch.no_grad():
            self.x = engine.runs.special(1, Special.DECISION_QUERY).float().cpu()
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


def tower_logits(engine: WorldActionModel, kv: Tensor) -> Logits:
    """The decisions' logits of the states ``rows`` of the contexts ``kv`` (``contexts``)."""
    inp = TowerInput(engine)
    return lambda tower, head, rows: inp.hidden(tower, kv[rows]) @ head.T


# ----------------------------------------------------------------------------- the path term
def encodings(engine: WorldActionModel, states: list[State], batch: int = 32) -> tuple[Tensor, Tensor]:
    """(the decision query's states (N, d), fp32, the context frames' token embeddings on their
    grid (N, gh, gw, F * d, ``path_head.frame_grid``), bf16): what the path and scene terms read
    of each state, whatever the decisions."""
    H, frames = [], []
    with torch.inference_mode():
        for k in range(0, len(states), batch):
            ctx = engine.runs.context([s.scene for s in states[k : k + batch]])
            x_ctx, _, h = decision_hidden(engine.runs, engine.runs.policy_layout, ctx, use_cache=False)
            H.append(h.float().cpu())
            frames.append(
                frame_grid(engine.cfg, x_ctx, engine.runs.policy_layout.starts["frames"]).to(torch.bfloat16).cpu()
            )
    return torch.cat(H), torch.cat(frames)


def state_points(vocab: DecisionVocabulary, speeds: Tensor) -> Tensor:
    """(N, decisions, P, 2) the points of every decision's own path under ``vocab`` at the states'
    speeds (N,), fp32."""
    return path_points(decision_poses(vocab, speeds.tolist()))


def initial_path_head(engine: WorldActionModel) -> PathHead:
    """The path term a fit starts from, fp32 on the CPU: the model's own, or one at zero."""
    if engine.model.path_head is not None:
        return copy.deepcopy(engine.model.path_head).float().cpu()
    return PathHead(engine.cfg).reset_output()


def path_logits(features: tuple[Tensor, Tensor, Tensor], prior: Tensor | None = None) -> Logits:
    """The decisions' logits of the states ``rows`` of ``features`` (``encodings``' two and
    ``state_points``), plus ``prior`` (states, decisions) where given (a scene term,
    ``scene_terms``: fixed while the head is fitted)."""
    H, frames, points = features
    if prior is None:
        return lambda term, head, rows: H[rows] @ head.T + term(frames[rows], points[rows])
    return lambda term, head, rows: H[rows] @ head.T + term(frames[rows], points[rows]) + prior[rows]


def scene_terms(head: SceneHead, vocab: DecisionVocabulary, frames: Tensor, speeds: Tensor, batch: int = 64) -> Tensor:
    """(N, decisions) the scene head's term (``model_core.scene_head``) of every state, fp32: the
    context frames' grids ``frames`` (``encodings``) at the states' speeds (N,)."""
    out = []
    with torch.no_grad():
        for k in range(0, len(frames), batch):
            v = speeds[k : k + batch]
            out.append(head(frames[k : k + batch], v, decision_poses(vocab, v.tolist())).cpu())
    return torch.cat(out)


def all_logits(module: nn.Module, head: Tensor, logits: Logits, rows: np.ndarray) -> Tensor:
    """The logits (rows, decisions) of the states ``rows`` under ``module`` and ``head``, in batches."""
    with torch.no_grad():
        return torch.cat([logits(module, head, r) for r in np.array_split(rows, max(1, len(rows) // 256))])
