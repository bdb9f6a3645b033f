"""Can GRPO move the served plans at all? The same few states, step after step: the groups are
sampled, rewarded and the policy updated as in ``training.grpo``, and every ``--every`` steps the
plans as served (argmax decision, temperature 0, the request's seed) are scored on those same
states, beside the best of the groups the run has sampled there. A planner that the objective
reaches climbs toward that best; one that it does not, stays where it started.

    python -m training.grpo_probe --init checkpoints/stage3 --states data/grpo/states0 --count 6 \\
        --steps 30 [the GRPO flags of the run under test]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from .grpo import PostTrainer
from .grpo_config import config_arguments, config_of
from .grpo_states import fork_states


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    config_arguments(ap)
    ap.add_argument("--count", type=int, default=6, help="states, drawn at random from --states")
    ap.add_argument("--every", type=int, default=5, help="score the served plans every this many steps")
    ap.add_argument("--out", default=None, help="write the curve as JSON")
    args = ap.parse_args(argv)
    c = config_of(args)
    c.states_per_step = args.count
    torch.set_num_threads(max(1, torch.get_num_threads()))
    trainer = PostTrainer(args.init, c)
    states = [s for root in args.states for s in fork_states(trainer.engine, root)]
    pick = np.random.default_rng(c.seed).choice(len(states), args.count, replace=False)
    states = [states[i] for i in pick]
    curve = [{"step": 0, "served": trainer.held_out(states)["held_out_reward"]}]
    print(f"step 0: served plans' reward {curve[0]['served']:.3f}")
    best = np.full(args.count, -np.inf)
    while trainer.step < c.steps:
        log = trainer.train_step(states)
        best = np.maximum(best, trainer.last_rewards.max(1).values.numpy())
        if trainer.step % args.every == 0 or trainer.step == c.steps:
            row = {
                "step": trainer.step,
                "served": trainer.held_out(states)["held_out_reward"],
                "best_sampled": float(best.mean()),
            }
            row.update({k: log[k] for k in ("reward", "kl_actions", "clip_frac") if k in log})
            curve.append(row)
            print(
                f"step {row['step']}: served {row['served']:.3f}, best sampled so far {row['best_sampled']:.3f}, "
                f"group mean {row.get('reward', float('nan')):.3f}, KL {row.get('kl_actions', float('nan')):.2f}"
            )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"config": asdict(c), "states": [s.name for s in states], "curve": curve}))


if __name__ == "__main__":
    main()
