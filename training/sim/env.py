"""highway-env as this project drives it: the scenarios, the headless camera, the drivable area.

Rendering is headless (``SDL_VIDEODRIVER=offscreen``, ``offscreen_rendering``; the ``dummy``
driver renders black frames), and SDL leaves the process's signals alone. The camera is a
bird's-eye view rotated so the ego drives to the right, ``PX_PER_M`` pixels per metre, the ego at
``EGO_PX`` of an ``IMAGE_H`` x ``IMAGE_W`` frame.
"""

from __future__ import annotations

import os

import numpy as np

from ..log_format import DT, RASTER, from_ego

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
# SDL turns SIGTERM and SIGINT into quit events nobody reads: a process that has rendered a frame
# would not stop on `kill` or Ctrl-C (a long post-training run, a pool's worker)
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

IMAGE_H, IMAGE_W = 128, 256


PX_PER_M = 4.0


EGO_PX = (64.0, 64.0)  # (column, row) of the ego in a frame; the config's camera geometry


RENDER = 448  # square render around the ego before rotation and cropping


MAX_AGENTS = 32


AGENT_RADIUS_M = 150.0


EGO_COLOUR = (50, 200, 0)


SCENARIOS: dict[str, dict] = {
    "highway-sparse": {
        "env": "highway-v0",
        "config": {"vehicles_density": 0.8, "lanes_count": 4, "vehicles_count": 30, "duration": 40},
    },
    "highway-dense": {
        "env": "highway-v0",
        "config": {"vehicles_density": 1.6, "lanes_count": 4, "vehicles_count": 45, "duration": 40},
    },
    "highway-3lane": {
        "env": "highway-v0",
        "config": {"vehicles_density": 1.2, "lanes_count": 3, "vehicles_count": 35, "duration": 40},
    },
    "merge": {"env": "merge-v0", "config": {"duration": 30}},
    "roundabout": {"env": "roundabout-v0", "config": {"duration": 30}},
    # the expert at 7 m/s, not the track's 10: its 15 m curves then need 3.3 m/s^2 sideways, inside
    # the action grid's 4 (at 10 m/s, 6.8)
    "racetrack": {"env": "racetrack-v0", "config": {"duration": 40, "other_vehicles": 4}, "expert_speed": 7.0},
}


def make_env(name: str):
    import gymnasium as gym
    import highway_env  # noqa: F401 - registers the environments

    spec = SCENARIOS[name]
    config = {
        "action": {"type": "ContinuousAction"},
        "observation": {"type": "Kinematics", "vehicles_count": 5},
        "policy_frequency": round(1 / DT),
        "simulation_frequency": round(1 / DT),
        "offscreen_rendering": True,
        "screen_width": RENDER,
        "screen_height": RENDER,
        "scaling": PX_PER_M,
        "centering_position": [0.5, 0.5],
        "show_trajectories": False,
        "render_agent": True,
        **spec["config"],
    }
    # merge-v0 and roundabout-v0 compute rewards with `action in [0, 2]`, which fails for a
    # continuous action array (already in the constructor's reset); the logs need no reward,
    # so this process's copies of the classes report none
    no_rewards(gym.envs.registration.load_env_creator(gym.spec(spec["env"]).entry_point))
    env = gym.make(spec["env"], render_mode="rgb_array", config=config)
    return env, config


def no_rewards(cls) -> None:
    """This process's copies of an environment class report no reward (see ``make_env``)."""
    cls._reward = lambda self, action: 0.0
    cls._rewards = lambda self, action: {}


def _lane_local(lane, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised lane-local (longitudinal, lateral) of world points for the lane kinds used here."""
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    if isinstance(lane, StraightLane):
        d = pts - lane.start
        lon, lat = d @ lane.direction, d @ lane.direction_lateral
        if isinstance(lane, SineLane):
            lat = lat - lane.amplitude * np.sin(lane.pulsation * lon + lane.phase)
        return lon, lat
    if isinstance(lane, CircularLane):
        d = pts - lane.center
        phi = np.arctan2(d[:, 1], d[:, 0])
        phi = lane.start_phase + ((phi - lane.start_phase + np.pi) % (2 * np.pi) - np.pi)
        return lane.direction * (phi - lane.start_phase) * lane.radius, lane.direction * (
            lane.radius - np.linalg.norm(d, axis=1)
        )
    coords = np.array([lane.local_coordinates(p) for p in pts])
    return coords[:, 0], coords[:, 1]


def drivable_raster(road, ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """Bit-packed drivable area around the ego, in its frame (see log_format.py)."""
    g = RASTER
    xs = g["raster_x0"] + g["raster_res"] * (np.arange(g["raster_nx"]) + 0.5)
    ys = g["raster_y0"] + g["raster_res"] * (np.arange(g["raster_ny"]) + 0.5)
    ex, ey = np.meshgrid(xs, ys, indexing="ij")
    return np.packbits(drivable(road, from_ego(np.stack([ex.ravel(), ey.ravel()], axis=1), ego_xy, ego_heading)))


def drivable(road, pts: np.ndarray) -> np.ndarray:
    """(N,) bool: which world points (N, 2) lie on the road, on any lane of the network (within
    its width, or a car's length past its ends): the drivable area of the logs' rasters, the
    scorer's DAC and the closed loop's off-road."""
    on = np.zeros(len(pts), dtype=bool)
    for tos in road.network.graph.values():
        for lanes in tos.values():
            for lane in lanes:
                lon, lat = _lane_local(lane, pts)
                on |= (
                    (np.abs(lat) <= lane.width / 2)
                    & (lon >= -lane.VEHICLE_LENGTH)
                    & (lon < lane.length + lane.VEHICLE_LENGTH)
                )
    return on


def on_road(road, position: np.ndarray) -> bool:
    """Whether a car's position is on the road (``drivable``). highway-env's own
    ``vehicle.on_road`` asks only the one lane nearest the car, which at a junction (a
    roundabout's entry joining its ring) can be the lane it is leaving."""
    return bool(drivable(road, np.asarray(position, dtype=np.float64)[None])[0])


def ego_frame_image(img: np.ndarray, heading: float) -> np.ndarray:
    """Rotate the square render so the ego drives to the right and crop the model's frame."""
    from PIL import Image

    pil = Image.fromarray(img)
    c = RENDER / 2
    # highway-env's screen has y down and heading clockwise; rotate counter-clockwise by heading
    pil = pil.rotate(np.degrees(heading), center=(c, c), resample=Image.BILINEAR, fillcolor=(100, 100, 100))
    left, top = int(c - EGO_PX[0]), int(c - EGO_PX[1])
    return np.asarray(pil.crop((left, top, left + IMAGE_W, top + IMAGE_H)), dtype=np.uint8)
