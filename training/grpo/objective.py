"""GRPO's objective (paper section 3.2, "Training objectives").

Group-relative advantages A_i = R_i - mean_j R_j (optionally over the group's standard deviation);
for k in (actions, decision) mean_i min(rho_i^k A_i, clip(rho_i^k, 1 - eps, 1 + eps) A_i) -
beta KL(pi^k || pi^k_ref), the KL by the k3 estimator per action token and for the decision; the one-step reconstruction
estimator of the action tokens' log-probability (d1, Zhao et al.: the sampled tokens with a causal
suffix replaced by uniform noise, scored in one forward pass of the policy sequence), and the
decision's log-probability at the decision query. ``training.grpo`` runs them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from model_core import Scene
from model_core.layouts import Special, nav_token

from ..train import context_payloads, forward


def group_advantages(rewards: Tensor, groups: Tensor, normalise: bool = False, eps: float = 1e-6) -> Tensor:
    """A_i = R_i - mean of R over i's group (``groups``: a group id per sample); with ``normalise``
    divided by the group's standard deviation (population), zero where the group's rewards agree."""
    n = int(groups.max()) + 1
    count = torch.zeros(n, dtype=rewards.dtype).index_add_(0, groups, torch.ones_like(rewards))
    mean = torch.zeros(n, dtype=rewards.dtype).index_add_(0, groups, rewards) / count
    adv = rewards - mean[groups]
    if normalise:
        var = torch.zeros(n, dtype=rewards.dtype).index_add_(0, groups, adv**2) / count
        std = var.sqrt()[groups]
        adv = torch.where(std > eps, adv / std.clamp_min(eps), torch.zeros_like(adv))
    return adv


def clipped_surrogate(logp: Tensor, logp_old: Tensor, adv: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """Per sample min(rho A, clip(rho, 1 - eps, 1 + eps) A), rho = exp(logp - logp_old); and
    whether the clip was the smaller term (the clip fraction's numerator)."""
    rho = torch.exp(logp - logp_old)
    unclipped, clipped = rho * adv, rho.clamp(1 - eps, 1 + eps) * adv
    return torch.minimum(unclipped, clipped), clipped < unclipped


def k3_kl(logp: Tensor, logp_ref: Tensor) -> Tensor:
    """The k3 estimator of KL(pi || pi_ref) at samples from pi: exp(d) - d - 1, d = logp_ref - logp (>= 0)."""
    d = logp_ref - logp
    return torch.exp(d) - d - 1


@dataclass
class Batch:
    """Rows of policy sequences: one per sampled plan (or forced decision)."""

    frames: Tensor  # (R, F * N) long
    ego: Tensor  # (R, 5)
    nav: Tensor  # (R,) token ids
    decision: Tensor  # (R,)
    tokens: Tensor  # (R, 40) the sampled action tokens

    def rows(self, idx: Tensor) -> Batch:
        return Batch(*(getattr(self, k)[idx] for k in ("frames", "ego", "nav", "decision", "tokens")))


def scene_tensors(scenes: list[Scene], cfg) -> tuple[Tensor, Tensor, Tensor]:
    """Frame tokens (B, F * N), ego states (B, ego_state_dim), navigation token ids (B,), as the engine's."""
    frames = torch.stack([torch.as_tensor(np.asarray(s.frame_tokens)).long().reshape(-1) for s in scenes])
    ego = torch.tensor([[*s.velocity, *s.acceleration, s.yaw_rate] for s in scenes], dtype=torch.float32)
    nav = torch.tensor([nav_token(s.command) for s in scenes])
    return frames, ego[:, : cfg.ego_state_dim], nav


def estimator_inputs(tokens: Tensor, vocab: int, gen: torch.Generator, full: float = 0.0) -> tuple[Tensor, Tensor]:
    """The one-step reconstruction estimator's input: per row a causal suffix from a uniform
    position k in [0, H) replaced by uniform noise, and for a share ``full`` of the rows every
    token (k = 0: d1's whole completion masked, and the input of the planner's first round);
    returns (input tokens, corrupted mask)."""
    R, H = tokens.shape
    keep = torch.randint(0, H, (R, 1), generator=gen)
    keep = torch.where(torch.rand(R, 1, generator=gen) < full, 0, keep) if full > 0 else keep
    hit = torch.arange(H)[None] >= keep
    noise = torch.randint(0, vocab, (R, H), generator=gen)
    return torch.where(hit, noise, tokens), hit


def policy_hidden(model, layout, b: Batch, inputs: Tensor) -> Tensor:
    """Hidden states (R, T, d) of the policy sequences of these rows with ``inputs`` as the action block."""
    p = context_payloads("policy", b.frames, b.ego, b.nav)
    p["decision_query"] = torch.full((len(inputs), 1), int(Special.DECISION_QUERY))
    p["decision"] = b.decision[:, None]
    p["actions"] = inputs
    return forward(model, layout, p)


def policy_logprobs(model, layout, b: Batch, inputs: Tensor) -> tuple[Tensor, Tensor]:
    """Per-token log p(A_h = tokens_h | inputs, D, C) (R, 40) and log p(D | C) (R,), fp32, one
    forward pass of the policy sequence."""
    h = policy_hidden(model, layout, b, inputs)
    logp_a = F.log_softmax(model.logits(model.action_head, h[:, layout.span("actions")]), -1)
    logp_d = F.log_softmax(model.logits(model.decision_head, h[:, layout.starts["decision_query"]]), -1)
    return logp_a.gather(-1, b.tokens[..., None]).squeeze(-1), logp_d.gather(-1, b.decision[:, None]).squeeze(-1)


def sequence_logprob(per_token: Tensor, mask: Tensor) -> Tensor:
    """The mean over each row's corrupted positions: log pi^A (R,)."""
    return (per_token * mask).sum(-1) / mask.sum(-1).clamp_min(1)


def grpo_loss(
    logp: tuple[Tensor, Tensor],
    old: tuple[Tensor, Tensor],
    ref: tuple[Tensor, Tensor],
    mask: Tensor,
    adv: Tensor,
    clip: float,
    beta: float,
) -> tuple[Tensor, dict[str, float]]:
    """The negative objective over samples (mean) for actions and decision, and its parts."""
    (tok, dec), (tok_old, dec_old), (tok_ref, dec_ref) = logp, old, ref
    sur_a, clipped_a = clipped_surrogate(sequence_logprob(tok, mask), sequence_logprob(tok_old, mask), adv, clip)
    sur_d, clipped_d = clipped_surrogate(dec, dec_old, adv, clip)
    kl_a = sequence_logprob(k3_kl(tok, tok_ref), mask)
    kl_d = k3_kl(dec, dec_ref)
    objective = sur_a + sur_d - beta * (kl_a + kl_d)
    parts = {
        "kl_actions": kl_a.mean().item(),
        "kl_decision": kl_d.mean().item(),
        "clip_frac": float(torch.cat([clipped_a, clipped_d]).float().mean()),
    }
    return -objective.mean(), parts
