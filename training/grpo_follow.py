"""Decisions that steer (``training.grpo``'s decision-following term): decision-consistent
action targets for a forced decision, the loss of the actions under it (with the decision held
at the reference's while the term runs alone), and a decision embedding that shares what it
learns across the decisions of one path primitive or speed profile."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model_core import WorldActionModel

from .grpo_objective import Batch, decision_kl, policy_hidden
from .train import corrupt_suffix


def follow_targets(
    engine: WorldActionModel, velocity: np.ndarray, decisions: list[int], base: np.ndarray, base_decision: int
) -> Tensor:
    """Decision-consistent action-token targets (n, 40, V) of ``decisions`` at one state: the
    controls ``base`` (40, 2) of a plan made under ``base_decision`` (the policy's own argmax
    plan), shifted by the difference between each decision's coarse controls and the base
    decision's, a_t(d) = a_t(base) + a_t(d) - a_t(base_decision). A tighter arc or a harder brake
    moves the plan by as much as the two skeletons differ, the refinement the context gave the
    base plan kept; the base decision's own target is the base plan. The coarse controls alone
    are no target: the decision head's top-D holds arcs far too tight for the speed (a 15 m
    radius at 17 m/s asks 19 m/s^2 sideways; the grid stops at ``accel_max``). Coarse controls:
    ``DecisionVocabulary.accelerations``; clipped to the action grid by ``dense_labels``."""
    acc = engine.decisions.accelerations(float(np.hypot(*velocity)))
    target = np.asarray(base, dtype=np.float64)[None] + acc[decisions] - acc[base_decision][None]
    return engine.tokenizer.dense_labels(torch.from_numpy(target)).float()


def follow_loss(
    model, layout, b: Batch, targets: Tensor, gen: torch.Generator, ref_decision: Tensor | None = None
) -> Tensor:
    """Soft cross-entropy of the actions under forced decisions (``b.tokens``: the targets' most
    probable tokens) against ``targets`` (R, 40, V), from the training corruption (a causal
    suffix, half of the rows fully corrupted); with ``ref_decision`` (R, n_decisions) the
    reference's p(D | C) of each row, plus KL(ref || policy) of the decision at the decision
    query, so that teaching the actions to read the decision leaves the choice of decision where
    it was (the decision's own objective is GRPO's)."""
    inputs = corrupt_suffix(b.tokens, targets.shape[-1], gen, full=0.5)
    h = policy_hidden(model, layout, b, inputs)
    logits = model.logits(model.action_head, h[:, layout.span("actions")])
    loss = -(targets * F.log_softmax(logits, -1)).sum(-1).mean()
    if ref_decision is not None:
        logp = F.log_softmax(model.logits(model.decision_head, h[:, layout.starts["decision_query"]]).float(), -1)
        loss = loss + decision_kl(ref_decision, logp)
    return loss


class DecisionEmbedding(nn.Module):
    """The decision embedding while post-training with ``--decision-factors``: each decision's row
    plus a learned vector of its path primitive and one of its speed profile (zero at the start),
    so that what the follow term teaches one decision ("brake harder", "a tighter arc") carries
    to every decision sharing that primitive or profile: 40 vectors to learn where the 400 rows
    are each seen a few times. ``materialise`` writes the rows back as a plain embedding."""

    def __init__(self, base: nn.Embedding, cfg) -> None:
        super().__init__()
        d = base.weight.shape[1]
        self.n_lat, self.n_lon = cfg.n_lateral, cfg.n_longitudinal
        self.weight = base.weight
        self.lateral = nn.Parameter(torch.zeros(self.n_lat, d))
        self.longitudinal = nn.Parameter(torch.zeros(self.n_lon, d))

    def rows(self) -> Tensor:
        factors = self.lateral[:, None] + self.longitudinal[None]  # index = i_lat * n_lon + j_lon
        return self.weight + factors.reshape(-1, self.weight.shape[1])

    def forward(self, index: Tensor) -> Tensor:
        return F.embedding(index, self.rows())

    def materialise(self) -> nn.Embedding:
        return nn.Embedding.from_pretrained(self.rows().detach().clone(), freeze=False)
