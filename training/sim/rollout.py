"""A plan driven in a copy of the simulator: what the closed loop would make of it.

The forks' scorer (``scoring``) judges a plan's poses against the other cars' recorded boxes,
which drive on as they did with the expert at the wheel; the closed loop judges the car the
controller really moves among cars that react to it, and a plan that ends where no one can stop
in time counts there a second later. ``drive_plan`` follows a plan's 4 s with the closed loop's
controller (``driver.PlanFollower``) from a snapshot of the simulator at the plan's state (the
other cars' IDM and MOBIL reacting to the ego), then lets the expert drive ``after_s`` more
(keeping its lane): collision and off-road as the closed loop counts them (``crashed``,
``env.on_road``), over the whole rollout.

Snapshots (``snapshot``): the unwrapped simulator (highway-env copies everything but the viewer)
with the route and the expert's target speed, pickled; ``ForkRecorder`` keeps one per fork.
They are this project's own data: never load one from elsewhere (``pickle``).
"""

from __future__ import annotations

import copy
import pickle

import numpy as np

from ..log_format import DT
from .driver import PlanFollower
from .env import no_rewards, on_road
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
