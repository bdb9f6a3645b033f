"""Closed loop: every policy drives the split's seeds in every scenario (``sim.driver.drive``),
in one process or a pool; collisions, off-road, either of them (failure), progress and mean speed
per policy and scenario, and every episode's outcome."""

from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np

from .common import load_worker_engine
from .log_format import split_seeds
from .sim.driver import POLICIES, drive
from .sim.env import SCENARIOS


def closed_loop(
    engine,
    per_scenario: int,
    split: str = "test",
    policies=POLICIES,
    checkpoint: str | None = None,
    workers: int = 1,
    first_seed: int = 0,
) -> dict:
    """Every policy drives the first ``per_scenario`` seeds of the split from ``first_seed`` on in
    every scenario (``sim.driver.drive``); with ``workers`` > 1 the episodes run in that many
    processes, each loading ``checkpoint`` once (the episodes are deterministic, so the figures are
    the same)."""
    seeds = split_seeds(split, per_scenario, first_seed)
    jobs = [(policy, sc, seed) for policy in policies for sc in SCENARIOS for seed in seeds]
    if workers > 1:
        if checkpoint is None:
            raise ValueError("closed_loop with workers > 1 needs the checkpoint's path")
        threads = max(1, (os.cpu_count() or 2) // workers)
        with mp.get_context("spawn").Pool(workers, _init_worker, (checkpoint, threads)) as pool:
            outcomes = pool.map(_drive_job, jobs)
    else:
        outcomes = [drive(engine, sc, seed, policy) for policy, sc, seed in jobs]
    runs = dict(zip(jobs, outcomes, strict=True))
    out = {}
    for policy in policies:
        out[policy] = {
            **closed_summary([runs[policy, sc, seed] for sc in SCENARIOS for seed in seeds]),
            "by_scenario": {sc: closed_summary([runs[policy, sc, seed] for seed in seeds]) for sc in SCENARIOS},
            "seeds": seeds,
            "per_episode": {sc: [runs[policy, sc, seed] for seed in seeds] for sc in SCENARIOS},
        }
    return out


_worker_engine = None


def _init_worker(checkpoint: str, threads: int) -> None:
    global _worker_engine
    _worker_engine = load_worker_engine(checkpoint, threads)


def _drive_job(job: tuple[str, str, int]) -> dict:
    policy, scenario, seed = job
    return drive(_worker_engine, scenario, seed, policy)


def closed_summary(runs: list[dict]) -> dict:
    return {
        "episodes": len(runs),
        "collision_rate": float(np.mean([r["collision"] for r in runs])),
        "offroad_rate": float(np.mean([r["offroad"] for r in runs])),
        "failure_rate": float(np.mean([r["collision"] or r["offroad"] for r in runs])),
        "progress_m": float(np.mean([r["progress_m"] for r in runs])),
        "mean_speed": float(np.mean([r["mean_speed"] for r in runs])),
    }
