"""Forks of the simulator: the expert's answers from the states a policy (or a push) reached.

``ForkRecorder`` watches a closed-loop episode (``driver.drive``) and, every so often, forks the
expert's future from the car's state and keeps a snapshot of the simulator there (``sim``, for
``rollout.drive_plan``); ``offset_log`` carries the car off its lane's centre and direction in a
copy and lets the keep-lane expert bring it back. Each fork is one log in the
logs' format, its first ``HISTORY_S`` marked ``perturbed`` (not the expert's driving), so
``logs.scene_at`` cuts one scene from it at the moment the expert takes over.
"""

from __future__ import annotations

import copy

import numpy as np

from ..log_format import DT, FRAME_EVERY
from .env import on_road
from .expert import expert_future
from .record import LogRows
from .rollout import snapshot

HISTORY_S = 1.0  # of the policy's driving before each fork: the scene's context frames


class ForkRecorder:
    """An observer of ``driver.drive``: it logs the model's run as the logs do, and every
    ``fork_every`` steps of the model's driving it forks the expert's future (``expert_future``)
    and keeps the fork's log."""

    def __init__(self, warmup: int, fork_every: int, off_road: bool = False, lane_change: bool = True) -> None:
        self.warmup, self.fork_every, self.history = warmup, fork_every, round(HISTORY_S / DT)
        self.off_road, self.lane_change = off_road, lane_change
        assert self.history % FRAME_EVERY == 0 and fork_every % FRAME_EVERY == 0
        self.past = LogRows()
        self.forks: list[dict] = []
        self.route: list = []
        self.target_speed = 0.0

    def __call__(self, env, step: int, frame: np.ndarray | None) -> None:
        v = env.unwrapped.vehicle
        if step == 0:  # the expert is at the wheel: its route and speed are the forks' too
            self.route, self.target_speed = list(v.route or []), float(v.target_speed)
        self.past.add_step(env.unwrapped)
        if frame is not None:
            self.past.add_frame(env, frame)
        driven = step - self.warmup  # steps the model has driven
        due = driven >= max(self.fork_every, self.history) and driven % self.fork_every == 0
        if due and not v.crashed and (self.off_road or on_road(env.unwrapped.road, v.position)):
            self.forks.append(self._fork(env, step))

    def _fork(self, env, step: int) -> dict:
        """The fork's log: the model's last ``history`` steps and this one, then the expert's future."""
        first = step - self.history
        future = expert_future(env, self.route, self.target_speed, lane_change=self.lane_change)
        log = (self.past.since(first, first // FRAME_EVERY) + future).arrays()
        perturbed = np.zeros(len(log["ego"]), dtype=bool)
        perturbed[: self.history] = True  # the model's actions, not the expert's
        # the simulator at the fork, to drive plans from (``rollout.drive_plan``)
        sim = np.frombuffer(snapshot(env, self.route, self.target_speed), dtype=np.uint8)
        return {"step": step, **log, "perturbed": perturbed, "sim": sim}


HISTORY_STEPS = round(HISTORY_S / DT)


def offset_log(env, route: list, target_speed: float, lateral: float, heading: float) -> dict | None:
    """Copy the simulator; carry the ego 1 s along a line ``heading`` rad off its lane's direction
    (left positive), ending ``lateral`` m off the lane's centre (left positive), at its present
    speed; then the keep-lane expert drives 4 s. Returns the log's arrays (``log_format.py``, the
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
