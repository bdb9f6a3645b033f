"""Shared pieces of the training stages: run directories, resumable state, progress logs."""

from __future__ import annotations

import json
import math
import random
import time
from pathlib import Path

import numpy as np
import torch

from model_core import WorldActionModel, load_checkpoint

BRAKE_MPS2 = 0.5  # a scene brakes where its future's mean longitudinal acceleration is below minus this


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def load_worker_engine(checkpoint: str, threads: int) -> WorldActionModel:
    """A pool worker's engine: this many torch threads (the cores shared among the workers), seed 0."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    return load_checkpoint(checkpoint)


def cosine_lr(step: int, total: int, peak: float, warmup: int) -> float:
    if step < warmup:
        return peak * (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return peak * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * t)))


class RunLog:
    """Appends one JSON line per logged step to ``<run>/<stage>.jsonl`` (the loss curve) and
    prints a progress line."""

    def __init__(self, run: Path, stage: str, total: int) -> None:
        self.path = run / f"{stage}.jsonl"
        self.stage, self.total, self.start = stage, total, time.time()

    def write(self, step: int, **values) -> None:
        rec = {"step": step, "time_s": round(time.time() - self.start, 1), **{k: float(v) for k, v in values.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        eta = (time.time() - self.start) / max(step, 1) * (self.total - step)
        parts = " ".join(f"{k}={v:.4g}" for k, v in values.items())
        print(f"[{self.stage}] {step}/{self.total} {parts} eta {eta / 60:.1f} min", flush=True)


def save_state(path: Path, **state) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def load_state(path: Path) -> dict | None:
    # resumable training state is written by this project only; weights_only keeps it pickle-free
    return torch.load(path, weights_only=True) if path.exists() else None


def plot_curves(run: Path, stage: str, panels: list[tuple[str, ...]]) -> None:
    """``<run>/<stage>.png`` from ``<run>/<stage>.jsonl`` (``RunLog``): a panel per tuple of keys
    against the step, the logged values only (held-out figures, logged every so often, marked)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in (run / f"{stage}.jsonl").read_text().splitlines()]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.2))
    for ax, keys in zip(axes, panels, strict=True):
        for k in keys:
            pts = [(r["step"], r[k]) for r in rows if k in r and r[k] == r[k]]
            if pts:
                ax.plot(*zip(*pts, strict=True), label=k, marker="." if k.startswith("held_out") else None)
        if ax.lines:  # a panel of terms this run did not use stays empty
            ax.legend(fontsize=7)
        ax.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(run / f"{stage}.png", dpi=90)
