"""Lane-offset logs: the expert's way back from a car set off its lane's centre and direction.

    python -m training.offsets --out data/offsets --episodes 24 --first-seed 400 --every 1.0

Closed loop, the model's cars drift slowly: a heading 0.01-0.04 rad off the lane's and 0.5-1.8 m
off its centre, with no sideways motion of their own to speak of. In the expert's logs such a
state is rare (the expert keeps its lane's centre, and where it is off it, it is changing lane
and moving sideways), and a trained model answers it with a bias rather than the way back
(``probes.lane_response``). Here the expert drives a training episode as ``collect`` does, and
every ``--every`` seconds the simulator is copied: in the copy the ego is carried for 1 s along a
straight line at its present speed, turned ``heading`` off its lane's direction and ending
``lateral`` off its centre (drawn uniformly from +-``--max-lateral`` m and +-``--max-heading``
rad, deterministic per seed and step), the other cars driving on as they do; then the IDM expert
takes the wheel, keeping the lane nearest the car (no MOBIL lane change), for 4 s
(``dagger.expert_future``). Each copy is one log in the DAgger forks' layout (the carried second
marked ``perturbed``), so ``dataset`` cuts one scene from it, at the moment the expert takes over,
with its way back as the label.

Files: ``<out>/train/<scenario>-<seed:05d>-<step:04d>.npz``, one per copy (none where the carried
line runs off the ego's lane segment or the car collides in it), and ``<out>/episodes/<scenario>-
<seed:05d>.json`` per episode, written last (an episode with one is complete and is skipped on
resume). Deterministic per seed; multiprocess.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from .configs import OffsetsConfig, add_flags, from_flags
from .log_format import DT, split_of, split_seeds
from .sim.env import SCENARIOS, make_env
from .sim.expert import install_expert
from .sim.forks import offset_log
from .sim.record import log_meta


def draw(seed: int, step: int, max_lateral: float, max_heading: float) -> tuple[float, float]:
    """The (lateral m, heading rad) of the copy at this step of this episode."""
    rng = np.random.default_rng([seed, step, 11])
    return float(rng.uniform(-max_lateral, max_lateral)), float(rng.uniform(-max_heading, max_heading))


def run_episode(
    scenario: str, seed: int, seconds: float, every_s: float, max_lateral: float, max_heading: float
) -> list[tuple[int, float, float, dict]]:
    """The expert drives the episode; every ``every_s`` seconds from 2 s on, one offset log.
    Returns (step, lateral, heading, log) for each log made."""
    env, config = make_env(scenario)
    env.reset(seed=seed)
    expert = install_expert(env, SCENARIOS[scenario].get("expert_speed"))
    route, target_speed = list(expert.route or []), float(expert.target_speed)
    u = env.unwrapped
    every, out = round(every_s / DT), []
    for step in range(int(min(seconds, config["duration"]) / DT)):
        if step >= round(2.0 / DT) and step % every == 0 and not u.vehicle.crashed:
            lateral, heading = draw(seed, step, max_lateral, max_heading)
            log = offset_log(env, route, target_speed, lateral, heading)
            if log is not None:
                out.append((step, lateral, heading, log))
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        if terminated or truncated:
            break
    env.close()
    return out


def episode_done_path(root: Path, scenario: str, seed: int) -> Path:
    return root / "episodes" / f"{scenario}-{seed:05d}.json"


def _job(args: tuple[str, int, str, float, float, float, float]) -> tuple[str, int, int]:
    scenario, seed, root, seconds, every, max_lateral, max_heading = args
    done = episode_done_path(Path(root), scenario, seed)
    if done.exists():
        return scenario, seed, -1
    np.random.seed(seed)
    logs = run_episode(scenario, seed, seconds, every, max_lateral, max_heading)
    for step, lateral, heading, log in logs:
        path = Path(root) / split_of(seed) / f"{scenario}-{seed:05d}-{step:04d}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        meta = log_meta(scenario, seed, perturbed=False, offset={"step": step, "lateral": lateral, "heading": heading})
        np.savez_compressed(tmp, meta=json.dumps(meta), **log)
        tmp.replace(path)
    done.parent.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps({"logs": len(logs)}))
    return scenario, seed, len(logs)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(ap, OffsetsConfig, {"scenarios": sorted(SCENARIOS)})
    args = from_flags(OffsetsConfig, ap.parse_args(argv))
    from tqdm import tqdm

    jobs = [
        (sc, seed, args.out, args.seconds, args.every, args.max_lateral, args.max_heading)
        for seed in split_seeds("train", args.episodes, args.first_seed)
        for sc in args.scenarios or sorted(SCENARIOS)
    ]
    total = 0
    with (
        mp.get_context("spawn").Pool(args.workers or os.cpu_count() or 1) as pool,
        tqdm(total=len(jobs), desc="episodes") as bar,
    ):
        for scenario, seed, n in pool.imap_unordered(_job, jobs):
            total += max(n, 0)
            bar.set_postfix_str(f"{scenario}-{seed} " + (f"{n} logs" if n >= 0 else "exists"))
            bar.update()
    print(f"done: {len(jobs)} episodes, {total} new offset logs in {args.out}")


if __name__ == "__main__":
    main()
