"""Driving logs from highway-env, driven by an IDM + MOBIL expert (format: ``training/log_format.py``).

    python -m training.collect --out data/logs --episodes 40 --workers 2

Scenarios: highway at three traffic densities, merge, roundabout, racetrack. The expert is
highway-env's ``IDMVehicle`` (IDM longitudinal control, MOBIL lane changes, the scenario's own
route) put in the place of the ego, so it ignores the action passed to ``step``. Each episode is
deterministic per seed, written atomically, and skipped when it already exists (resumable).
With ``--perturb``, the expert's controls are pushed off now and then (the wheel taken for a
0.1-0.3 rad/s turn, or an acceleration offset, for 0.5-2 s, deterministic per seed) and it
recovers by itself: the logs then show the car off the lane centre or off its speed and the way
back, states a learned policy reaches on its own in closed loop and that clean expert driving
never shows; the pushed steps are logged, and no training scene has one in its future.
With ``--lead-brake``, the car ahead of the expert in its lane is made to brake now and then
(2-4.5 m/s^2 for 1.5-3 s): the logs then show a lead car closing in and the expert braking for
it, which the IDM's wide gaps otherwise hardly ever ask of it. With ``--headway LO HI`` the
expert keeps a time gap drawn per episode from that range (the IDM's own is 1.5 s), so that it
also follows as close as a learned policy does and brakes from there. The expert itself is not
pushed, so every scene of such a log is a label. With ``--speed-range LO HI`` the expert drives at
a speed drawn per episode from that range (m/s) instead of the scenario's: in the same curves at
other speeds, the logs then show that the sideways acceleration a curve needs goes with the
square of the speed (evaluate's curve-speed response: the default's plans keep theirs when given
a lower speed).
The simulator, the expert and its pushes live in ``training/sim``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from .configs import CollectConfig, add_flags, from_flags
from .log_format import DT, FRAME_EVERY, SPLITS, split_of
from .sim.env import SCENARIOS, make_env
from .sim.expert import car_ahead, install_expert, lead_brakes, perturbations, push
from .sim.record import LogRows, log_meta


def run_episode(
    scenario: str,
    seed: int,
    perturb: bool = False,
    push_scale: float = 1.0,
    lead_brake: bool = False,
    headway: tuple[float, float] | None = None,
    speed_range: tuple[float, float] | None = None,
) -> dict:
    env, config = make_env(scenario)
    env.reset(seed=seed)
    speed = SCENARIOS[scenario].get("expert_speed")
    if speed_range is not None:
        speed = round(float(np.random.default_rng([seed, 17]).uniform(*speed_range)), 2)
    expert = install_expert(env, speed)
    if headway is not None:
        expert.TIME_WANTED = round(float(np.random.default_rng([seed, 13]).uniform(*headway)), 3)
    u = env.unwrapped
    n_steps = int(round(config["duration"] / DT))
    yaw_push, acc_push = perturbations(seed, n_steps + 1, push_scale) if perturb else (np.zeros(n_steps + 1),) * 2
    brake = lead_brakes(seed, n_steps + 1) if lead_brake else np.zeros(n_steps + 1)
    lead = None  # the car braking in the event under way
    braked = []  # (step, deceleration) of each event that found a car ahead
    rows = LogRows()
    for step in range(n_steps + 1):
        push(expert, yaw_push[step], acc_push[step])
        if brake[step]:
            if lead is None and (lead := car_ahead(u.road, expert)) is not None:
                braked.append((step, round(float(brake[step]), 2)))
            if lead is not None:
                push(lead, 0.0, 0.0, brake[step])
        elif lead is not None:
            push(lead, 0.0, 0.0)
            lead = None
        rows.add_step(u)
        if step % FRAME_EVERY == 0:
            rows.add_frame(env)
        if step == n_steps:
            break
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        if terminated or truncated:
            break
    env.close()
    meta = log_meta(
        scenario,
        seed,
        perturbed=perturb,
        push_scale=push_scale if perturb else None,
        lead_brakes=braked if lead_brake else None,
        headway_s=expert.TIME_WANTED,
        headway_drawn=headway is not None,
        drawn_speed=speed if speed_range is not None else None,
    )
    n = len(rows.ego)
    return {"meta": json.dumps(meta), **rows.arrays(), "perturbed": (yaw_push != 0)[:n] | (acc_push != 0)[:n]}


def episode_path(root: Path, scenario: str, seed: int) -> Path:
    return root / split_of(seed) / f"{scenario}-{seed:05d}.npz"


def _job(args: tuple[str, int, str, dict]) -> tuple[str, int, int]:
    """(scenario, seed, root, run_episode's keyword options) -> (scenario, seed, steps written,
    -1 where the episode was already there)."""
    scenario, seed, root, options = args
    path = episode_path(Path(root), scenario, seed)
    if path.exists():
        return scenario, seed, -1
    np.random.seed(seed)
    data = run_episode(scenario, seed, **options)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **data)
    tmp.replace(path)
    return scenario, seed, len(data["ego"])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(ap, CollectConfig, {"split": list(SPLITS), "scenarios": sorted(SCENARIOS)})
    args = from_flags(CollectConfig, ap.parse_args(argv))
    from tqdm import tqdm

    options = {
        "perturb": args.perturb,
        "push_scale": args.push_scale,
        "lead_brake": args.lead_brake,
        "headway": args.headway,
        "speed_range": args.speed_range,
    }
    seeds = [s for s in range(args.first_seed, args.first_seed + args.episodes) if args.split in (None, split_of(s))]
    jobs = [(sc, seed, args.out, options) for seed in seeds for sc in args.scenarios or sorted(SCENARIOS)]
    steps = 0
    with (
        mp.get_context("spawn").Pool(args.workers or os.cpu_count() or 1) as pool,
        tqdm(total=len(jobs), desc="episodes") as bar,
    ):
        for scenario, seed, n in pool.imap_unordered(_job, jobs):
            steps += max(n, 0)
            bar.set_postfix_str(f"{scenario}-{seed} {'exists' if n < 0 else f'{n} steps'}")
            bar.update()
    print(f"done: {len(jobs)} episodes in {args.out} ({steps} new steps)")


if __name__ == "__main__":
    main()
