"""The expert (highway-env's IDM + MOBIL ``IDMVehicle``) put at the ego's wheel, pushes and
forced brakes of the cars around it, the route, and the expert's future from a copy of the
simulator."""

from __future__ import annotations

import copy

import numpy as np

from ..log_format import DT, FRAME_EVERY
from .env import EGO_COLOUR
from .record import LogRows

HORIZON_STEPS = 40  # of the expert's future: 4 s at 10 Hz


def install_expert(
    env,
    speed: float | None = None,
    target_speed: float | None = None,
    route: list | None = None,
    lane_change: bool = True,
):
    """Put an IDM + MOBIL vehicle in the ego's place, keeping its position, lane and route (driving
    at ``speed`` where given, else at the ego's; aiming for ``target_speed``, else that speed;
    following ``route`` where given, else the ego's; without ``lane_change``, MOBIL never moves it
    off its lane); returns it."""
    from highway_env.vehicle.behavior import IDMVehicle

    u = env.unwrapped
    ego = u.vehicle
    expert = IDMVehicle(
        u.road,
        ego.position.copy(),
        heading=ego.heading,
        speed=ego.speed if speed is None else speed,
        target_lane_index=getattr(ego, "target_lane_index", None) or ego.lane_index,
        target_speed=target_speed,
        route=list(route or getattr(ego, "route", None) or []) or None,
        enable_lane_change=lane_change,
    )
    expert.color = EGO_COLOUR
    u.road.vehicles[u.road.vehicles.index(ego)] = expert
    u.controlled_vehicles[0] = expert
    return expert


def perturbations(seed: int, n_steps: int, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Per step (yaw rate rad/s, acceleration offset m/s^2), zero outside the pushes: one
    push every 5-9 s, 60% of them a yaw rate of 0.1-0.3 rad/s for 0.5-1 s, the others an
    acceleration of 1.5-3 m/s^2 for 1-2 s, either sign; magnitudes times ``scale``."""
    rng = np.random.default_rng([seed, 7])
    yaw, acc = np.zeros(n_steps), np.zeros(n_steps)
    step = int(rng.uniform(3, 6) / DT)
    while step < n_steps:
        sign = rng.choice([-1.0, 1.0])
        if rng.random() < 0.6:
            n = int(rng.uniform(0.5, 1.0) / DT)
            yaw[step : step + n] = sign * scale * rng.uniform(0.1, 0.3)
        else:
            n = int(rng.uniform(1.0, 2.0) / DT)
            acc[step : step + n] = sign * scale * rng.uniform(1.5, 3.0)
        step += n + int(rng.uniform(5, 9) / DT)
    return yaw, acc


def lead_brakes(seed: int, n_steps: int) -> np.ndarray:
    """Per step the deceleration (m/s^2, zero outside the events) forced on the car ahead of the
    ego: one event every 4-8 s, the first after 3-6 s, 2-4.5 m/s^2 held for 1.5-3 s."""
    rng = np.random.default_rng([seed, 11])
    brake = np.zeros(n_steps)
    step = int(rng.uniform(3, 6) / DT)
    while step < n_steps:
        n = int(rng.uniform(1.5, 3.0) / DT)
        brake[step : step + n] = rng.uniform(2.0, 4.5)
        step += n + int(rng.uniform(4, 8) / DT)
    return brake


def car_ahead(road, vehicle, within_m: float = 60.0):
    """The car ahead of this vehicle in its lane, within this distance, or None."""
    front, _ = road.neighbour_vehicles(vehicle, vehicle.lane_index)
    if front is None or np.linalg.norm(front.position - vehicle.position) > within_m:
        return None
    return front


def bicycle_steering(curvature: float, length: float) -> float:
    """The steering angle (rad, left positive) that holds highway-env's kinematic bicycle of this
    length on a path of this curvature (1/m, left positive): slip angle beta = atan(tan(steer) / 2),
    yaw rate = speed * sin(beta) / (length / 2). highway-env itself steers clockwise on its y-down
    screen, so its action is the negative of this."""
    beta = np.arcsin(np.clip(curvature * length / 2, -1.0, 1.0))
    return float(np.arctan(2.0 * np.tan(beta)))


def push(vehicle, yaw_rate: float, acceleration: float, brake: float = 0.0) -> None:
    """Override what the vehicle's own controller decides, every time it decides: a yaw-rate push
    takes the wheel (the lane controller, strong as it is, would cancel an added offset at once),
    an acceleration push adds to the IDM's, a brake holds its acceleration at -brake or below
    (the IDM, slowed below its speed, would otherwise speed up against it)."""
    decide = type(vehicle).act

    def act(action=None):
        decide(vehicle, action)
        if yaw_rate:
            steer = bicycle_steering(yaw_rate / max(vehicle.speed, 1.0), vehicle.LENGTH)
            vehicle.action["steering"] = -float(np.clip(steer, -np.pi / 4, np.pi / 4))
        vehicle.action["acceleration"] += acceleration
        if brake:
            vehicle.action["acceleration"] = min(vehicle.action["acceleration"], -brake)

    vehicle.act = act


SIM_RADIUS_M = 120.0  # cars farther from the ego are dropped from a copy: none reaches it within 6 s


def near_cars_only(u) -> None:
    """Drop from the (copied) simulator ``u`` the cars farther than ``SIM_RADIUS_M`` from the ego."""
    ego = u.vehicle
    u.road.vehicles = [
        v for v in u.road.vehicles if v is ego or np.linalg.norm(v.position - ego.position) <= SIM_RADIUS_M
    ]


def lean_step(u, action: np.ndarray) -> None:
    """``step`` of the unwrapped simulator without the observation, reward and info that a copy's
    rollout never reads (3-4 ms a step)."""
    u.time += 1 / u.config["policy_frequency"]
    u._simulate(action)


def route_ahead(route: list, lane_index) -> list:
    """The route from the road the car is on (all of it where that road is not on the route)."""
    done = [k for k, r in enumerate(route) if tuple(r[:2]) == tuple(lane_index[:2])]
    return list(route[done[0] :] if done else route)


def expert_future(
    env,
    route: list,
    target_speed: float,
    steps: int = HORIZON_STEPS,
    frames: bool = True,
    lane_change: bool = True,
    in_place: bool = False,
    lean: bool = False,
) -> LogRows:
    """Copy the simulator, put the expert at the wheel of the copy in the ego's present state,
    and record its next ``steps`` steps (with ``frames``, the camera frame and raster every 0.5 s;
    without ``lane_change``, the expert keeps the lane nearest the car: no MOBIL lane change).
    The original simulator is left as it was; with ``in_place`` (a simulator that is itself a
    throwaway copy) it is driven and closed instead of copied. ``lean`` (without frames): the
    copy keeps only the cars near the ego (``near_cars_only``) and steps without observations
    (``lean_step``), running on past the episode's end: 5-10 times faster, the same rows."""
    # highway-env copies everything but the viewer
    fork = env.unwrapped if in_place else copy.deepcopy(env.unwrapped)
    if lean:
        near_cars_only(fork)
    install_expert(
        fork, target_speed=target_speed, route=route_ahead(route, fork.vehicle.lane_index), lane_change=lane_change
    )
    rows = LogRows()
    try:
        for step in range(1, steps + 1):
            terminated = truncated = False
            if lean:
                lean_step(fork, np.zeros(2, dtype=np.float32))
            else:
                _, _, terminated, truncated, _ = fork.step(np.zeros(2, dtype=np.float32))
            rows.add_step(fork)
            if frames and step % FRAME_EVERY == 0:
                rows.add_frame(fork)
            if terminated or truncated:
                break
    finally:
        fork.close()
    return rows
