"""GRPO's groups and their reward: sampled plans per state (``plan_groups``), and every top-D
decision of a state planned as served and scored (``decision_groups``, the decision-level update
with the whole top-D enumerated instead of a sampled few)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from model_core import PlanOptions, WorldActionModel

from .grpo_states import State
from .scoring import pdms, score
from .sim.rollout import drive_on, drive_plan


def plan_groups(engine: WorldActionModel, states: list[State], decision_level: list[bool], c, seed: int):
    """G plans per state from the engine's planner (``c``: the run's ``GRPOConfig``); returns
    (decisions (S, G), tokens (S, G, 40), poses (S, G, 40, 3)) where poses integrate the final
    tokens from the state's velocity."""
    opts = [
        PlanOptions(
            rounds=c.rounds,
            decision="sample" if dl else "argmax",
            top_d=c.top_d,
            n_samples=c.group,
            temperature=c.temperature,
            seed=seed * 1000 + i,
        )
        for i, dl in enumerate(decision_level)
    ]
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        results = engine.plan([s.scene for s in states], opts)
    decisions = torch.tensor([[x.decision_index for x in r.samples] for r in results])
    tokens = torch.tensor(np.stack([[x.action_tokens for x in r.samples] for r in results])).long()
    if c.expert:  # under the decision its sample had: the group's own where grouped under the argmax
        tokens[:, -1] = torch.as_tensor(np.stack([s.expert for s in states])).long()
    return decisions, tokens, token_poses(engine, tokens, states)


def token_poses(engine: WorldActionModel, tokens: Tensor, states: list[State]) -> np.ndarray:
    """(S, G, 40) action tokens -> (S, G, 40, 3) poses integrated from each state's velocity."""
    S, G, H = tokens.shape
    tok = engine.tokenizer
    vel = torch.tensor(np.stack([s.velocity for s in states]), dtype=torch.float64).repeat_interleave(G, 0)
    return tok.integrate(tok.prototypes[tokens.reshape(-1, H)], vel).reshape(S, G, H, 3).numpy()


def rewards(states: list[State], poses: np.ndarray, penalty: float = 0.0, simulate: float | None = None) -> Tensor:
    """PDMS of each plan (S, G) against its state, minus ``penalty`` per collision and per leaving
    the road. With ``simulate`` (seconds of the expert after the plan) NC and DAC are the closed
    loop's instead of the forks' scorer's: each plan driven in a copy of the simulator at its state
    (``simulated``); TTC, EP and comfort stay the scorer's. ``judged`` also puts the policy at the
    wheel after the plan."""
    return judged(states, poses, penalty, simulate)[0]


def judged(
    states: list[State],
    poses: np.ndarray,
    penalty: float,
    simulate: float | None,
    policy: WorldActionModel | None = None,
    follow_s: float = 1.0,
) -> tuple[Tensor, Tensor]:
    """``rewards`` (S, G) and whether each plan collides or leaves the road (S, G), by the same
    judges; with ``policy`` the simulated ones drive the plan's first ``follow_s`` and the policy on
    for ``simulate`` seconds (``simulated``)."""
    subs = [score(p, s.scoring) for s, p in zip(states, poses, strict=True)]
    if simulate is not None:
        nc, dac = simulated(states, poses, simulate, policy, follow_s)
        for sub, n, d in zip(subs, nc, dac, strict=True):
            sub["nc"], sub["dac"] = n, d
            sub["pdms"] = pdms(sub["nc"], sub["dac"], sub["ttc"], sub["ep"], sub["c"])
    out = [sub["pdms"] - penalty * ((1 - sub["nc"]) + (1 - sub["dac"])) for sub in subs]
    failed = [1 - sub["nc"] * sub["dac"] for sub in subs]
    return torch.tensor(np.stack(out), dtype=torch.float32), torch.tensor(np.stack(failed), dtype=torch.float32)


def simulated(
    states: list[State],
    poses: np.ndarray,
    after_s: float,
    policy: WorldActionModel | None = None,
    follow_s: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(no collision (S, G), stayed on the road (S, G)) of each plan (S, G, 40, 3), driven in a
    copy of the simulator at its state, the other cars reacting: without ``policy`` the plan's 4 s
    and the expert ``after_s`` more (``sim.rollout.drive_plan``); with it the plan's first
    ``follow_s``, then ``policy`` at the wheel as in the closed loop for ``after_s`` more, every
    distinct plan's rollout in one lockstep batch (``sim.rollout.drive_on``, bf16 as served)."""
    for s in states:
        if s.sim is None:
            raise ValueError(f"state {s.name} has no simulator snapshot (fork logs from before snapshots were kept)")
    if policy is None:
        runs = [[drive_plan(s.sim, p, after_s) for p in group] for s, group in zip(states, poses, strict=True)]
    else:  # plans alike in a group (decoded as served, many are) drive alike: one rollout each
        keys = [[np.asarray(p).tobytes() for p in group] for group in poses]
        distinct = {(i, key): (i, g) for i, group in enumerate(keys) for g, key in enumerate(group)}
        jobs = list(distinct.values())
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            done = drive_on(
                policy,
                [states[i].sim for i, _ in jobs],
                [poses[i][g] for i, g in jobs],
                [states[i].scene.frame_tokens for i, _ in jobs],
                follow_s,
                after_s,
            )
        by_key = dict(zip(distinct, done, strict=True))
        runs = [[by_key[i, key] for key in group] for i, group in enumerate(keys)]
    nc = np.array([[not r["collision"] for r in group] for group in runs], float)
    return nc, np.array([[not r["offroad"] for r in group] for group in runs], float)


def decision_groups(
    engine: WorldActionModel, states: list[State], dprobs: Tensor, top_d: int, rounds: int, reward: Callable
) -> tuple[Tensor, Tensor]:
    """Each state's top-D decisions under ``dprobs`` (S, n_decisions), each forced and planned as
    served (temperature 0, ``rounds`` rounds), and the plans' reward: (decisions (S, D), rewards
    (S, D)). What a decision is worth is what the planner makes of it, not its coarse trajectory,
    which the plans follow only in part and which can lie beyond the action grid."""
    tops = torch.topk(dprobs, top_d, dim=-1).indices
    S, D = tops.shape
    opts = [PlanOptions(rounds=rounds, decision=int(d)) for d in tops.flatten()]
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        results = engine.plan([s.scene for s in states for _ in range(D)], opts)
    poses = np.stack([r.samples[0].poses for r in results]).reshape(S, D, *results[0].samples[0].poses.shape)
    return tops, reward(states, poses)
