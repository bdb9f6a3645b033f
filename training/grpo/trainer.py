"""GRPO's run: the trainer (``PostTrainer``) and the command (``python -m training.grpo``); the
package's docstring says what it does."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from model_core import PlanOptions, WorldActionModel, save_checkpoint
from model_core.checkpoint import load_model
from model_core.layouts import policy_layout

from ..common import RunLog, cosine_lr, load_state, plot_curves, save_state, seed_everything
from ..configs import GRPOConfig, add_flags, from_flags
from ..lora import ADAPTER_CONFIG, add_lora, add_lora_back, policy_heads, remove_lora
from .objective import (
    Batch,
    estimator_inputs,
    group_advantages,
    grpo_loss,
    policy_logprobs,
    scene_tensors,
)
from .sampling import plan_groups, rewards
from .states import Refreshes, State, fork_states, log_states, refresh_states


# ----------------------------------------------------------------------------- the run
class PostTrainer:
    """Holds the policy (LoRA on the initial weights), the frozen reference and the optimiser."""

    def __init__(self, init: str | Path, c: GRPOConfig, reward: Callable | None = None) -> None:
        """``reward(states, poses (S, G, 40, 3)) -> (S, G)``; default: PDMS less the penalty (``rewards``)."""
        self.c = c
        seed_everything(c.seed)
        self.model, self.raw = load_model(init, dtype=torch.float32)
        self.ref, _ = load_model(init, dtype=torch.float32)
        self.ref.requires_grad_(False)
        self.cfg = self.model.cfg
        self.wrapped = add_lora(self.model, c.seed)
        for m in (self.model.decision_embed, *policy_heads(self.model)):
            m.weight.requires_grad_(True)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(self.params, lr=c.lr, betas=(0.9, 0.95), weight_decay=0.0)
        self.layout = policy_layout(self.cfg)
        self.engine = WorldActionModel(self.model)  # samples with the current weights
        self.reward = reward or partial(rewards, penalty=c.penalty)
        self.gen = torch.Generator().manual_seed(c.seed)
        self.step = 0
        self.last_rewards: Tensor | None = None  # (S, G) of the last step's groups

    # -- state
    def trainable_state(self) -> dict[str, Tensor]:
        return {k: v.detach().clone() for k, v in self.model.named_parameters() if v.requires_grad}

    def save(self, path: Path, extra: dict) -> None:
        save_state(
            path,
            model=self.trainable_state(),
            opt=self.opt.state_dict(),
            step=self.step,
            gen=self.gen.get_state(),
            **extra,
        )

    def load(self, st: dict) -> None:
        missing = self.model.load_state_dict(st["model"], strict=False)
        assert not missing.unexpected_keys, missing.unexpected_keys
        self.opt.load_state_dict(st["opt"])
        self.gen.set_state(st["gen"])
        self.step = st["step"]

    # -- one step
    def train_step(self, states: list[State]) -> dict[str, float]:
        """One update from these states: groups sampled, rewarded and ``inner`` GRPO updates."""
        c, n = self.c, len(states)
        lr = cosine_lr(self.step, c.steps, c.lr, c.warmup)
        for g in self.opt.param_groups:
            g["lr"] = lr
        frames, ego, nav = scene_tensors([s.scene for s in states], self.cfg)
        log: dict[str, float] = {"lr": lr}
        decisions, tokens, poses = plan_groups(self.engine, states, c, self.step + c.seed * 7919)
        R = self.reward(states, poses)  # (S, G)
        self.last_rewards = R
        rows = torch.arange(n).repeat_interleave(tokens.shape[1])  # a group per state
        adv = group_advantages(R.flatten(), rows, c.normalise)
        b = Batch(frames[rows], ego[rows], nav[rows], decisions.flatten(), tokens.flatten(0, 1))
        inputs, mask = estimator_inputs(b.tokens, self.cfg.action_vocab, self.gen, c.estimator_full)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            old = policy_logprobs(self.model, self.layout, b, inputs)
            ref = policy_logprobs(self.ref, self.layout, b, inputs)
        old, ref = tuple(x.clone() for x in old), tuple(x.clone() for x in ref)  # out of inference mode
        for _ in range(c.inner):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                cur = policy_logprobs(self.model, self.layout, b, inputs)
                loss, parts = grpo_loss(cur, old, ref, mask, adv, c.clip, c.kl)
            self._update(loss)
        log.update(
            parts,
            reward=float(R.mean()),
            reward_best=float(R.max(1).values.mean()),
            adv_abs=float(adv.abs().mean()),
            live=float((adv.abs() > 0).float().mean()),  # groups whose rewards all agree teach only the KL
        )
        self.step += 1
        return log

    def _update(self, loss: Tensor) -> None:
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, 1.0)
        self.opt.step()

    # -- evaluation and export
    def held_out(self, states: list[State]) -> dict[str, float]:
        """The argmax plans (temperature 0), decoded as served, on these states: their mean PDMS
        (``held_out_reward``)."""
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            results = self.engine.plan([s.scene for s in states], PlanOptions(rounds=self.c.rounds))
        poses = np.stack([r.samples[0].poses for r in results])[:, None]
        return {"held_out_reward": float(rewards(states, poses).mean())}

    def export(self, out: Path, card: dict) -> Path:
        """The post-trained checkpoint: the initial weights and the LoRA adapter (merged at load), bf16."""
        adapter = remove_lora(self.model, self.wrapped)
        try:
            return save_checkpoint(
                self.model,
                out,
                dtype=torch.bfloat16,
                card=card,
                adapter=adapter,
                adapter_config=ADAPTER_CONFIG,
            )
        finally:
            self.wrapped = add_lora_back(self.model, self.wrapped)


PLOT = [  # the curves of ``<run>/grpo.png``, a panel per tuple
    ("reward", "reward_best", "held_out_reward"),
    ("kl_actions", "kl_decision"),
    ("clip_frac",),
]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", default="checkpoints/stage3", help="the stage-3 checkpoint: start and reference")
    ap.add_argument("--states", nargs="*", default=[], help="fork-log directories (dagger's --out)")
    add_flags(ap, GRPOConfig)
    ap.add_argument("--logs", default=None, help="also logged scenes of this log directory's training split")
    ap.add_argument("--run", default="runs/grpo")
    ap.add_argument("--out", default=None, help="write the post-trained checkpoint here")
    ap.add_argument("--held-out", type=float, default=0.05, help="share of the states held out for the reward curve")
    args = ap.parse_args(argv)
    c = from_flags(GRPOConfig, args)
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    trainer = PostTrainer(args.init, c)
    states: list[State] = []
    for root in args.states:
        states += fork_states(trainer.engine, root)
    if args.logs:
        states += log_states(trainer.engine, args.logs)
    if not states:
        raise SystemExit("no states: give --states (fork logs) and/or --logs")
    rng = np.random.default_rng(c.seed)
    order = rng.permutation(len(states))
    n_held = max(1, round(args.held_out * len(states)))
    held = [states[i] for i in order[:n_held]]
    pool = [states[i] for i in order[n_held:]]
    print(f"{len(pool)} training states, {len(held)} held out")
    state_path = run / "grpo_state.pt"
    st = load_state(state_path)
    if st is not None:
        trainer.load(st)
        print(f"resuming at step {trainer.step}")
    log = RunLog(run, "grpo", c.steps)
    (run / "grpo_config.json").write_text(json.dumps({**asdict(c), "init": args.init, "states": args.states}, indent=1))
    card = {
        "name": f"discrete-wam-{trainer.cfg.name}",
        "trained": True,
        "training": trainer.raw.get("card", {}).get("training", {}),
        "post_training": {**asdict(c), "init": args.init, "states": args.states, "method": "grpo"},
    }

    if trainer.step == 0:
        log.write(0, **trainer.held_out(held))
    refreshes = Refreshes(run, st is not None, c.refresh_every)
    pool = refreshes.replay(pool, trainer.step)
    while trainer.step < c.steps:
        if (r := refreshes.round_at(trainer.step)) is not None:
            pool = refreshes.apply(pool, r, partial(refresh_states, trainer.engine, r, c.refresh_episodes))
            print(f"refresh {r}: {len(refreshes.rounds[r])} states from the policy of step {trainer.step}")
        pick = np.random.default_rng([c.seed, trainer.step]).choice(len(pool), c.states_per_step, replace=False)
        t = time.time()
        values = trainer.train_step([pool[i] for i in pick])
        values["step_s"] = time.time() - t
        if trainer.step % c.eval_every == 0 or trainer.step == c.steps:
            values.update(trainer.held_out(held))
            trainer.save(state_path, {})
        log.write(trainer.step, **values)
    plot_curves(run, "grpo", PLOT)
    if args.out:
        trainer.export(Path(args.out), card)
        print(f"wrote {args.out}")
