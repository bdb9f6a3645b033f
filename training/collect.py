"""Driving logs from highway-env, driven by an IDM + MOBIL expert (format: ``training/logs.py``).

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
Rendering is headless (``SDL_VIDEODRIVER=offscreen``, ``offscreen_rendering``; the ``dummy``
driver renders black frames).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from .logs import DT, FRAME_EVERY, RASTER, from_ego, split_of

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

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
    cls = gym.envs.registration.load_env_creator(gym.spec(spec["env"]).entry_point)
    cls._reward = lambda self, action: 0.0
    cls._rewards = lambda self, action: {}
    env = gym.make(spec["env"], render_mode="rgb_array", config=config)
    return env, config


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
    """Bit-packed drivable area around the ego, in its frame (see logs.py)."""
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


class LogRows:
    """A log's rows as they are recorded (format: logs.py): per step the ego, the other vehicles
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
    """A log's ``meta`` (logs.py): the episode, the steps and frames, camera and raster geometry,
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
    ap.add_argument("--out", default="data/logs")
    ap.add_argument("--episodes", type=int, default=40, help="episodes per scenario")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--scenarios", nargs="*", default=sorted(SCENARIOS))
    ap.add_argument("--perturb", action="store_true", help="push the expert off now and then (recovery data)")
    ap.add_argument("--push-scale", type=float, default=1.0, help="with --perturb: push magnitudes times this")
    ap.add_argument("--lead-brake", action="store_true", help="make the car ahead brake now and then")
    ap.add_argument(
        "--headway", type=float, nargs=2, metavar=("LO", "HI"), help="the expert's time gap (s), per episode"
    )
    ap.add_argument(
        "--speed-range", type=float, nargs=2, metavar=("LO", "HI"), help="the expert's speed (m/s), per episode"
    )
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    args = ap.parse_args(argv)
    from tqdm import tqdm

    options = {
        "perturb": args.perturb,
        "push_scale": args.push_scale,
        "lead_brake": args.lead_brake,
        "headway": args.headway,
        "speed_range": args.speed_range,
    }
    jobs = [(sc, args.first_seed + k, args.out, options) for k in range(args.episodes) for sc in args.scenarios]
    steps = 0
    with mp.get_context("spawn").Pool(args.workers) as pool, tqdm(total=len(jobs), desc="episodes") as bar:
        for scenario, seed, n in pool.imap_unordered(_job, jobs):
            steps += max(n, 0)
            bar.set_postfix_str(f"{scenario}-{seed} {'exists' if n < 0 else f'{n} steps'}")
            bar.update()
    print(f"done: {len(jobs)} episodes in {args.out} ({steps} new steps)")


if __name__ == "__main__":
    main()
