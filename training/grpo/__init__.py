"""Reward-guided post-training (paper section 3.2, "Post Training"): GRPO over the engine's own
token-edit plans, rewarded by the scorer's PDMS.

    python -m training.grpo --init checkpoints/stage3 --states data/grpo/states0 --run runs/grpo \\
        --out runs/grpo/checkpoint

States (``states``): the forks of the current model's closed-loop drives, each with the
scorer's view of its next 4 s and the expert's path there; logged scenes (``--logs``) can be mixed
in. With ``--refresh-every`` the current policy drives new training seeds every so often and its
forks replace the oldest states (on-policy; kept in the run directory for a resumed run).

Sampling. Per state a group of G plans from the engine's own token-edit planner, under the most
probable decision, decoded as served (``--temperature`` 0: the plans differ by their initial
noise). With ``--expert`` the expert's plan (its path as action tokens) takes the last place of
each group: an off-policy candidate, scored and weighted like the others, so that a group in a
curve holds a plan that follows it even where the policy samples none (its ratio is taken against
the sampling policy's probability of those tokens, as for the others). The decision level is
``training.outcomes``: every decision's outcome, exact, with no sampled group.

Estimator. The action tokens' log-probabilities come from one forward pass over a corrupted
input (``objective.estimator_inputs``): a causal suffix of uniform length replaced by noise,
and for a share ``--estimator-full`` of the rows every token, as d1 masks the whole completion and
as the planner's first round starts (a clean prefix teaches continuations the planner rarely asks).

Reward. PDMS of each plan against its state's future (``scoring.score``: NC, DAC, TTC, EP,
comfort), minus ``--penalty`` for each of a collision and leaving the drivable area.

Objective (the paper's equation; ``objective``): group-relative advantages; for actions and
decision the clipped surrogate with rho = pi_theta / pi_old against the policy that sampled the
group (the paper's equation writes pi_ref in the ratio; we clip against the sampling policy, as GRPO
does, and keep the reference in the KL term), minus beta KL to the frozen initial (stage-3) model.

LoRA (rank 16; the heads and the decision embedding in full),
bf16 autocast, AdamW, seeded, resumable (``<run>/grpo_state.pt``). Curves in ``<run>/grpo.jsonl``
(reward, KL, clip fraction, held-out reward), plotted to ``<run>/grpo.png``.
"""

from .trainer import PostTrainer, main

__all__ = ["PostTrainer", "main"]
