"""The parallel token-editing loop (the paper's iterative refinement), shared by the action block
of ``plan`` and the future visual block of ``imagine`` and ``surprise``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from schedulers import RoundInput, RoundStats, make_scheduler

from .calls import Abandoned, Cancelled, sampled
from .runtime import generator


@dataclass
class EditGroup:
    """Rows edited together by one scheduler."""

    scheduler: Any
    rows: list[int]
    index: slice | Tensor  # selects the group's rows
    rounds: int
    temperature: float
    generator: torch.Generator


def candidates(probs: Tensor, temperature: float, gen: torch.Generator) -> Tensor:
    if not sampled(temperature):
        return probs.argmax(-1)
    p = probs.clamp_min(1e-30).log().div(temperature).softmax(-1).reshape(-1, probs.shape[-1])
    return torch.multinomial(p.cpu(), 1, generator=gen).view(probs.shape[:-1]).to(probs.device)


def edit_groups(row_req: list[int], opts: list, device: torch.device) -> list[EditGroup]:
    """Rows sharing scheduler, parameters and rounds (and drawing no random candidates) are
    edited as one group by one scheduler; a row's answer is the same in any group. ``opts``:
    checked options (``calls.checked_options``), each group edited by its first request's
    scheduler (one that an earlier group of this run took already is built afresh: a scheduler
    keeps state over its run)."""
    by_key: dict[Any, list[int]] = {}
    for row, req in enumerate(row_req):
        o = opts[req]
        temperature = getattr(o, "temperature", 0.0)
        key = req if sampled(temperature) else (o.scheduler, tuple(sorted(o.scheduler_params.items())), o.rounds)
        by_key.setdefault(key, []).append(row)
    groups, taken = [], set()
    for rows in by_key.values():
        o = opts[row_req[rows[0]]]
        sched = o.built if id(o.built) not in taken else make_scheduler(o.scheduler, o.scheduler_params)
        taken.add(id(sched))
        temperature = getattr(o, "temperature", 0.0)
        index = slice(0, len(row_req)) if len(rows) == len(row_req) else torch.tensor(rows, device=device)
        groups.append(EditGroup(sched, rows, index, o.rounds, temperature, generator(o.seed, "edit-sample")))
    return groups


def edit(step_fn, init_tokens: Tensor, groups: list[EditGroup], cancelled: Cancelled | None = None):
    """The editing loop shared by every stream. ``step_fn(tokens) -> probs (R, N, V)``. A row
    stops when its rounds are spent or when one of its rounds (after the first) accepts
    nothing; its input is then unchanged, so further rounds could not change it either.
    Returns the final tokens, the committed distributions (each position's last accepted
    prediction) and the per-row round statistics. ``cancelled()``, asked before every round,
    stops the loop with ``Abandoned``."""
    tokens = init_tokens
    R = tokens.shape[0]
    committed: Tensor | None = None
    prev: Tensor | None = None
    stats: list[list[RoundStats]] = [[] for _ in range(R)]
    live = torch.ones(R, dtype=torch.bool, device=tokens.device)
    for r in range(1, max(g.rounds for g in groups) + 1):
        if cancelled is not None and cancelled():
            raise Abandoned()
        probs = step_fn(tokens)
        if committed is None:
            committed = probs.clone()
        new_tokens = tokens.clone()
        for g in groups:
            if r > g.rounds:
                live[g.index] = False
                continue
            g_live = live[g.index]
            if not bool(g_live.any()):
                continue
            p = probs[g.index]
            cand = candidates(p, g.temperature, g.generator)
            out = g.scheduler.step(RoundInput(r, p, cand, tokens[g.index], None if prev is None else prev[g.index]))
            accept = out.accept & g_live[:, None]
            new_tokens[g.index] = torch.where(accept, out.tokens, tokens[g.index])
            if r > 1:
                committed[g.index] = torch.where(accept[..., None], p, committed[g.index])
            for row, alive, st in zip(g.rows, g_live.tolist(), out.stats, strict=True):
                if alive:
                    stats[row].append(st)
            if r > 1:
                live[g.index] = g_live & accept.any(-1)
        tokens, prev = new_tokens, probs
        if not bool(live.any()):
            break
    assert committed is not None
    return tokens, committed, stats
