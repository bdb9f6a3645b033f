"""``training.grpo``'s configuration: a field per knob of the run, and a command-line flag per field."""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass


@dataclass
class GRPOConfig:
    steps: int = 200
    states_per_step: int = 6
    group: int = 8  # G plans per state
    argmax_share: float = 0.5  # states grouped under the argmax decision; the others decision-level
    top_d: int = 16
    temperature: float = 1.0
    rounds: int = 3
    clip: float = 0.2  # epsilon
    kl: float = 0.04  # beta
    penalty: float = 0.0  # subtracted per collision and per leaving the drivable area
    normalise: bool = False  # advantages over the group's standard deviation
    inner: int = 2  # updates per sampled batch
    lr: float = 2e-4
    warmup: int = 10
    seed: int = 0
    eval_every: int = 20
    refresh_every: int = 0  # 0: the given states only
    refresh_episodes: int = 1  # per scenario
    expert: bool = False  # the expert's plan replaces a group's last sample (an off-policy candidate)
    estimator_full: float = 0.0  # share of the estimator's rows with every action token corrupted
    heads_lr: float = 1.0  # the heads' and the decision embedding's learning rate, times lr (0: frozen, LoRA alone)
    decide: float = 0.0  # weight of the decision-level term over every top-D decision planned (``decision_groups``)
    simulate: bool = False  # the reward's NC and DAC from each plan driven in the simulator (``rewards``)
    sim_after: float = 2.0  # seconds driven on after a simulated plan (by the expert, or with sim_policy the policy)
    sim_policy: bool = False  # the policy itself drives on from sim_follow s into the plan (``drive_on``)
    sim_follow: float = 1.0  # seconds of the plan followed before the policy takes over
    screen_every: int = 0  # steps between closed-loop screenings (``grpo_screen``); 0: none, the last weights
    screen_seeds: int = 6  # training seeds per scenario a screening drives


def config_arguments(ap: argparse.ArgumentParser) -> None:
    """``--init``, ``--states`` and a flag per ``GRPOConfig`` field (``config_of`` reads them back)."""
    ap.add_argument("--init", default="checkpoints/stage3", help="the stage-3 checkpoint: start and reference")
    ap.add_argument("--states", nargs="*", default=[], help="fork-log directories (dagger's --out)")
    for f, v in asdict(GRPOConfig()).items():
        flag = "--" + f.replace("_", "-")
        if isinstance(v, bool):
            ap.add_argument(flag, action="store_true", default=v)
        else:
            ap.add_argument(flag, type=type(v), default=v)


def config_of(args: argparse.Namespace) -> GRPOConfig:
    return GRPOConfig(**{f: getattr(args, f) for f in asdict(GRPOConfig())})
