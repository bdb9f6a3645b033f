"""DAgger logs: the expert's answers on the states a checkpoint reaches when it drives itself.

    python -m training.dagger --checkpoint runs/v2/checkpoint --out data/dagger/v2 --episodes 30

Open-loop imitation only ever sees the expert's own states; in closed loop the model's small
errors take it where the expert never was (a heading off the lane by 0.05 rad, a lane line
half crossed, 25 m/s where the expert slows to 20), and it has no example of the way back. Here
the model drives highway-env on training seeds as ``sim.driver.drive`` does (the expert the first
second, then the model replanning every 0.5 s). Every ``--fork-every`` seconds of its driving
the simulator is copied and, in the copy, the IDM + MOBIL expert takes the wheel from exactly
that state (keeping its lane nearest the car, its route and the scenario's target speed) and
drives 4 s. Each fork is one log (format: ``log_format.py``) of the model's last second, its history,
followed by the expert's 4 s: ``perturbed`` marks the model's steps, so ``scene_at`` cuts one
scene from each fork, at the moment the expert took over, with the expert's future as its label.
Forks are taken only while the car is on the road (``--fork-off-road`` for all). With
``--keep-lane`` the forks' expert makes no MOBIL lane change, so its answer to a drift is the way
back to its lane's centre and heading. (Why these defaults: ``docs/experiments.md``.)

Files: ``<out>/train/<scenario>-<seed:05d>-<step:04d>.npz``, one per fork (with the simulator's
snapshot at the fork, ``sim``: ``sim.rollout``), and
``<out>/rollouts/<scenario>-<seed:05d>.json`` per episode (the model's own run: collision,
off-road, seconds; written last, so an episode with one is complete and skipped on resume).
Deterministic per seed and checkpoint; multiprocess (each worker loads the checkpoint once).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from .common import load_worker_engine
from .configs import DaggerConfig, add_flags, from_flags
from .log_format import DT, SPLITS, split_of, split_seeds
from .sim.driver import drive, warmup_steps
from .sim.env import SCENARIOS
from .sim.forks import HISTORY_S, ForkRecorder
from .sim.record import log_meta

_engine = None


def _init_worker(checkpoint: str, threads: int) -> None:
    global _engine
    _engine = load_worker_engine(checkpoint, threads)


def run_episode(
    engine,
    scenario: str,
    seed: int,
    seconds: float,
    fork_every_s: float,
    off_road: bool = False,
    lane_change: bool = True,
) -> tuple[list[dict], dict]:
    """The model drives one episode (``sim.driver.drive``); returns the forks' logs and its own outcome."""
    recorder = ForkRecorder(warmup_steps(engine.cfg), round(fork_every_s / DT), off_road, lane_change)
    outcome = drive(engine, scenario, seed, "model", seconds, observer=recorder)
    return recorder.forks, {**outcome, "forks": len(recorder.forks)}


def rollout_path(root: Path, scenario: str, seed: int) -> Path:
    return root / "rollouts" / f"{scenario}-{seed:05d}.json"


def _job(args: tuple[str, int, str, float, float, bool, bool]) -> tuple[str, int, dict | None]:
    scenario, seed, root, seconds, fork_every, off_road, lane_change = args
    done = rollout_path(Path(root), scenario, seed)
    if done.exists():
        return scenario, seed, None
    np.random.seed(seed)
    forks, outcome = run_episode(_engine, scenario, seed, seconds, fork_every, off_road, lane_change)
    for fork in forks:
        step = fork.pop("step")
        path = Path(root) / split_of(seed) / f"{scenario}-{seed:05d}-{step:04d}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        dag = {
            "checkpoint": _engine.checkpoint_id,
            "fork_step": step,
            "model_steps": round(HISTORY_S / DT),
            "lane_change": lane_change,
        }
        meta = log_meta(scenario, seed, perturbed=False, dagger=dag)
        np.savez_compressed(tmp, meta=json.dumps(meta), **fork)
        tmp.replace(path)
    done.parent.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps({"checkpoint": _engine.checkpoint_id, **outcome}))
    return scenario, seed, outcome


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(ap, DaggerConfig, {"split": list(SPLITS), "scenarios": sorted(SCENARIOS)})
    args = from_flags(DaggerConfig, ap.parse_args(argv))
    from tqdm import tqdm

    jobs = [
        (sc, seed, args.out, args.seconds, args.fork_every, args.fork_off_road, not args.keep_lane)
        for seed in split_seeds(args.split, args.episodes, args.first_seed)
        for sc in args.scenarios or sorted(SCENARIOS)
    ]
    workers = args.workers or os.cpu_count() or 1
    threads = max(1, (os.cpu_count() or 2) // workers)
    outcomes = []
    with (
        mp.get_context("spawn").Pool(workers, _init_worker, (args.checkpoint, threads)) as pool,
        tqdm(total=len(jobs), desc="episodes") as bar,
    ):
        for scenario, seed, outcome in pool.imap_unordered(_job, jobs):
            if outcome is not None:
                outcomes.append(outcome)
            bar.set_postfix_str(f"{scenario}-{seed} " + (f"{outcome['forks']} forks" if outcome else "exists"))
            bar.update()
    if outcomes:
        print(
            f"done: {len(jobs)} episodes, {sum(o['forks'] for o in outcomes)} new forks in {args.out}; the model's "
            f"own runs: collisions {np.mean([o['collision'] for o in outcomes]):.0%}, "
            f"off-road {np.mean([o['offroad'] for o in outcomes]):.0%}"
        )


if __name__ == "__main__":
    main()
