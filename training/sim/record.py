"""Recording the simulator as a log (format: ``training/log_format.py``)."""

from __future__ import annotations

import numpy as np

from ..log_format import DT, FRAME_EVERY, RASTER, split_of
from .env import (
    AGENT_RADIUS_M,
    EGO_PX,
    IMAGE_H,
    IMAGE_W,
    MAX_AGENTS,
    PX_PER_M,
    SCENARIOS,
    drivable_raster,
    ego_frame_image,
)


class LogRows:
    """A log's rows as they are recorded (format: log_format.py): per step the ego, the other vehicles
    and whether the ego is in a collision; per frame the camera frame and the drivable raster."""

    def __init__(self) -> None:
        self.ego: list = []
        self.agents: list = []
        self.crashed: list = []
        self.frames: list = []
        self.drivable: list = []

    def add_step(self, u) -> None:
        """This step of the simulator ``u``: the ego's pose and velocity, and the other vehicles
        within AGENT_RADIUS_M, nearest first."""
        v = u.vehicle
        agents = np.full((MAX_AGENTS, 6), np.nan, dtype=np.float32)
        near = [o for o in u.road.vehicles if o is not v and np.linalg.norm(o.position - v.position) < AGENT_RADIUS_M]
        near.sort(key=lambda o: np.linalg.norm(o.position - v.position))
        for k, o in enumerate(near[:MAX_AGENTS]):
            agents[k] = [*o.position, o.heading, o.speed, o.LENGTH, o.WIDTH]
        self.ego.append([*v.position, v.heading, *v.velocity, v.speed])
        self.agents.append(agents)
        self.crashed.append(bool(v.crashed))

    def add_frame(self, env, frame: np.ndarray | None = None) -> None:
        """The camera frame (rendered here unless given) and the drivable raster around the ego now."""
        u = env.unwrapped
        v = u.vehicle
        self.frames.append(ego_frame_image(env.render(), v.heading) if frame is None else frame)
        self.drivable.append(drivable_raster(u.road, v.position, v.heading))

    def since(self, step: int, frame: int) -> LogRows:
        """The rows from this step and this frame on."""
        out = LogRows()
        out.ego, out.agents, out.crashed = self.ego[step:], self.agents[step:], self.crashed[step:]
        out.frames, out.drivable = self.frames[frame:], self.drivable[frame:]
        return out

    def __add__(self, later: LogRows) -> LogRows:
        out = LogRows()
        for k in vars(out):
            setattr(out, k, getattr(self, k) + getattr(later, k))
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The log's arrays of these rows, frames every FRAME_EVERY steps from the first."""
        return {
            "ego": np.array(self.ego),
            "agents": np.stack(self.agents),
            "crashed": np.array(self.crashed),
            "frame_steps": np.arange(len(self.frames)) * FRAME_EVERY,
            "frames": np.stack(self.frames),
            "drivable": np.stack(self.drivable),
        }


def log_meta(scenario: str, seed: int, **extra) -> dict:
    """A log's ``meta`` (log_format.py): the episode, the steps and frames, camera and raster geometry,
    the scenario's setup, and ``extra``."""
    return {
        "scenario": scenario,
        "seed": seed,
        "split": split_of(seed),
        "dt": DT,
        "frame_every": FRAME_EVERY,
        "camera_px_per_m": PX_PER_M,
        "camera_ego_px": list(EGO_PX),
        "image": [IMAGE_H, IMAGE_W],
        **RASTER,
        **extra,
        "expert_speed": SCENARIOS[scenario].get("expert_speed"),
        "env": SCENARIOS[scenario]["env"],
        "config": SCENARIOS[scenario]["config"],
    }
