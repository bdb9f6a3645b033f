"""Lane-offset logs: the expert's way back from a car set off its lane's centre and direction.

    python -m training.offsets --out data/offsets --episodes 24 --first-seed 400 --every 1.0

Closed loop, the model's cars drift slowly: a heading 0.01-0.04 rad off the lane's and 0.5-1.8 m
off its centre, with no sideways motion of their own to speak of. In the expert's logs such a
state is rare (the expert keeps its lane's centre, and where it is off it, it is changing lane
and moving sideways), and a trained model answers it with a bias rather than the way back
(``evaluate.lane_response``). Here the expert drives a training episode as ``collect`` does, and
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
import copy
import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from .collect import LogRows, install_expert, log_meta, make_env, on_road
from .dagger import HISTORY_S, expert_future, train_seeds
from .logs import DT, FRAME_EVERY, split_of

HISTORY_STEPS = round(HISTORY_S / DT)


def offset_log(env, route: list, target_speed: float, lateral: float, heading: float) -> dict | None:
    """Copy the simulator; carry the ego 1 s along a line ``heading`` rad off its lane's direction
    (left positive), ending ``lateral`` m off the lane's centre (left positive), at its present
    speed; then the keep-lane expert drives 4 s. Returns the log's arrays (``logs.py``, the
    carried steps ``perturbed``), or None where the line leaves the lane segment, the car collides
    or leaves the road on it. The original simulator is left as it was."""
    u = copy.deepcopy(env.unwrapped)
    car = u.vehicle
    try:
        index = car.lane_index
        lane = u.road.network.get_lane(index)
        s0, _ = lane.local_coordinates(car.position)
        speed = float(car.speed)
        ds, dlat = speed * np.cos(heading) * DT, speed * np.sin(heading) * DT
        if s0 + ds * HISTORY_STEPS > lane.length:
            return None
        lat0 = lateral - dlat * HISTORY_STEPS
        rows = LogRows()
        for k in range(HISTORY_STEPS + 1):
            if k:
                u.step(np.zeros(2, dtype=np.float32))  # the other cars drive on
            s = s0 + k * ds
            # highway-env: lateral positive to the right of the lane, heading clockwise
            car.position = lane.position(s, -(lat0 + k * dlat))
            car.heading, car.speed = lane.heading_at(s) - heading, speed
            car.lane_index, car.lane = index, lane
            if car.crashed or not on_road(u.road, car.position):
                return None
            rows.add_step(u)
            if k % FRAME_EVERY == 0:
                rows.add_frame(u)
        car.target_lane_index = index
        future = expert_future(u, route, target_speed, lane_change=False, in_place=True)  # drives the copy on
    finally:
        u.close()  # (closing twice is harmless: expert_future closes it too)
    log = (rows + future).arrays()
    perturbed = np.zeros(len(log["ego"]), dtype=bool)
    perturbed[:HISTORY_STEPS] = True
    return {**log, "perturbed": perturbed}


def draw(seed: int, step: int, max_lateral: float, max_heading: float) -> tuple[float, float]:
    """The (lateral m, heading rad) of the copy at this step of this episode."""
    rng = np.random.default_rng([seed, step, 11])
    return float(rng.uniform(-max_lateral, max_lateral)), float(rng.uniform(-max_heading, max_heading))


def run_episode(
    scenario: str, seed: int, seconds: float, every_s: float, max_lateral: float, max_heading: float
) -> list[tuple[int, float, float, dict]]:
    """The expert drives the episode; every ``every_s`` seconds from 2 s on, one offset log.
    Returns (step, lateral, heading, log) for each log made."""
    from .collect import SCENARIOS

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
    from .collect import SCENARIOS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="data/offsets")
    ap.add_argument("--episodes", type=int, default=24, help="training seeds per scenario")
    ap.add_argument("--first-seed", type=int, default=400)
    ap.add_argument("--scenarios", nargs="*", default=sorted(SCENARIOS))
    ap.add_argument("--seconds", type=float, default=20.0, help="of each episode (at most the scenario's)")
    ap.add_argument("--every", type=float, default=1.0, help="seconds between the copies (a multiple of 0.5)")
    ap.add_argument("--max-lateral", type=float, default=1.5, help="m off the lane's centre, at most")
    ap.add_argument("--max-heading", type=float, default=0.05, help="rad off the lane's direction, at most")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    args = ap.parse_args(argv)
    from tqdm import tqdm

    jobs = [
        (sc, seed, args.out, args.seconds, args.every, args.max_lateral, args.max_heading)
        for seed in train_seeds(args.first_seed, args.episodes)
        for sc in args.scenarios
    ]
    total = 0
    with mp.get_context("spawn").Pool(args.workers) as pool, tqdm(total=len(jobs), desc="episodes") as bar:
        for scenario, seed, n in pool.imap_unordered(_job, jobs):
            total += max(n, 0)
            bar.set_postfix_str(f"{scenario}-{seed} " + (f"{n} logs" if n >= 0 else "exists"))
            bar.update()
    print(f"done: {len(jobs)} episodes, {total} new offset logs in {args.out}")


if __name__ == "__main__":
    main()
