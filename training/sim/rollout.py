"""A plan driven in a copy of the simulator: what the closed loop would make of it.

The forks' scorer (``scoring``) judges a plan's poses against the other cars' recorded boxes,
which drive on as they did with the expert at the wheel; the closed loop judges the car the
controller really moves among cars that react to it, and a plan that ends where no one can stop
in time counts there a second later. ``drive_plan`` follows a plan's 4 s with the closed loop's
controller (``driver.PlanFollower``) from a snapshot of the simulator at the plan's state (the
other cars' IDM and MOBIL reacting to the ego), then lets the expert drive ``after_s`` more
(keeping its lane): collision and off-road as the closed loop counts them (``crashed``,
``env.on_road``), over the whole rollout.

``drive_on`` asks what the policy itself makes of where a plan leads: each plan followed for its
first ``follow_s`` from its snapshot, then the model at the wheel as in the closed loop (a camera
frame every 0.5 s tokenised as it comes, a new plan every 0.5 s) for ``policy_s`` more, every
rollout's plans made in one batch at each replan; collision and off-road over the whole rollout.

Snapshots (``snapshot``): the unwrapped simulator (highway-env copies everything but the viewer)
with the route and the expert's target speed, pickled; ``ForkRecorder`` keeps one per fork.
They are this project's own data: never load one from elsewhere (``pickle``).
"""

from __future__ import annotations

import copy
import pickle

import numpy as np

from ..logs import DT, FRAME_EVERY
from .driver import ModelDriver, PlanFollower
from .env import ego_frame_image, no_rewards, on_road
from .expert import install_expert, lean_step, near_cars_only, route_ahead


def snapshot(env, route: list, target_speed: float) -> bytes:
    """The simulator now (the ego in its present state), to drive plans from later."""
    return pickle.dumps((copy.deepcopy(env.unwrapped), list(route), float(target_speed)))


class _FixedPlan(PlanFollower):
    """One plan, followed to its end without replanning."""

    def __init__(self, route: list, poses: np.ndarray) -> None:
        super().__init__(route)
        self.poses = poses

    def plan(self, road, vehicle) -> np.ndarray:
        return self.poses


def _load(snap: bytes):
    """(simulator, route, target speed) of a snapshot, the cars beyond ``SIM_RADIUS_M`` dropped."""
    u, route, target_speed = pickle.loads(snap)
    no_rewards(type(u))  # in a process that never made this scenario's environment too
    near_cars_only(u)
    return u, route, target_speed


def drive_plan(snap: bytes, poses: np.ndarray, after_s: float = 2.0) -> dict:
    """Follow ``poses`` (40, 2+), in the ego frame of the snapshot's car, from the snapshot for
    their length, then the expert for ``after_s``; returns {"collision", "offroad", "progress_m"}
    (the distance the car drove while following the plan)."""
    u, route, target_speed = _load(snap)
    follower = _FixedPlan(route, np.asarray(poses, dtype=np.float64))
    crashed = offroad = False
    progress = 0.0
    n_plan = len(poses)
    try:
        for k in range(n_plan + round(after_s / DT)):
            if k == n_plan:
                install_expert(
                    u, target_speed=target_speed, route=route_ahead(route, u.vehicle.lane_index), lane_change=False
                )
            car = u.vehicle
            action = follower.act(u.road, car, k, replan=k == 0) if k < n_plan else np.zeros(2, np.float32)
            lean_step(u, action)
            car = u.vehicle
            if k < n_plan:
                progress += car.speed * DT
            crashed |= bool(car.crashed)
            offroad |= not on_road(u.road, car.position)
            if crashed or offroad:
                break
    finally:
        u.close()
    return {"collision": crashed, "offroad": offroad, "progress_m": progress}


class _Continued(ModelDriver):
    """At the wheel of one of ``drive_on``'s rollouts: the candidate plan first, then the plans
    ``drive_on`` makes for every rollout at once (``next``); the context frames start as the
    state's, whose last is the snapshot's moment."""

    def __init__(self, engine, route: list, poses: np.ndarray, frame_tokens: np.ndarray) -> None:
        super().__init__(engine, route)
        self.frames.extend(np.asarray(frame_tokens))
        self.next = np.asarray(poses, dtype=np.float64)

    def plan(self, road, vehicle) -> np.ndarray:
        return self.next


def drive_on(
    engine,
    snaps: list[bytes],
    poses: list[np.ndarray],
    frame_tokens: list[np.ndarray],
    follow_s: float,
    policy_s: float,
) -> list[dict]:
    """Each plan ``poses[i]`` (40, 2+, the ego frame of snapshot ``snaps[i]``'s car) followed for
    ``follow_s`` from its snapshot, then ``engine``'s own plans every 0.5 s for ``policy_s`` more,
    from the camera frames of the rollout (the context before the snapshot: the state's
    ``frame_tokens[i]``, (n_context_frames, tokens)); the plans of all live rollouts are made in
    one ``engine.plan`` batch (``ModelDriver``'s options), under the caller's dtype context.
    Returns per rollout {"collision", "offroad", "progress_m"} (the distance driven)."""
    every = FRAME_EVERY
    follow, total = round(follow_s / DT), round((follow_s + policy_s) / DT)
    if follow % every or total % every:
        raise ValueError(f"follow_s and policy_s must be multiples of {every * DT:g} s")
    runs = []
    for snap, p, ft in zip(snaps, poses, frame_tokens, strict=True):
        u, route, _ = _load(snap)
        driver = _Continued(engine, route, p, ft)
        runs.append({"u": u, "driver": driver, "collision": False, "offroad": False, "progress_m": 0.0})
    try:
        for k in range(total):
            live = [r for r in runs if not (r["collision"] or r["offroad"])]
            if not live:
                break
            for r in live:
                car = r["u"].vehicle
                frame = ego_frame_image(r["u"].render(), car.heading) if k and k % every == 0 else None
                r["driver"].observe(car, frame)
            replan = k >= follow and (k - follow) % every == 0
            if replan:
                scenes = [r["driver"].scene(r["u"].road, r["u"].vehicle) for r in live]
                for r, result in zip(live, engine.plan(scenes, live[0]["driver"].options), strict=True):
                    r["driver"].next = result.samples[0].poses
            for r in live:
                u = r["u"]
                lean_step(u, r["driver"].act(u.road, u.vehicle, k, replan=k == 0 or replan))
                car = u.vehicle
                r["progress_m"] += car.speed * DT
                r["collision"] |= bool(car.crashed)
                r["offroad"] |= not on_road(u.road, car.position)
    finally:
        for r in runs:
            r["u"].close()
    return [{k: r[k] for k in ("collision", "offroad", "progress_m")} for r in runs]
