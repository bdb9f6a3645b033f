"""The closed loop: a policy at the wheel of highway-env's action-steered ego.

A plan every 0.5 s (the model's, the expert's own from a fork of the simulator, or constant
velocity), and a pure-pursuit and speed controller that follows it from where the car really is.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from model_core import PlanOptions, Scene
from model_core.decisions import DecisionVocabulary

from ..log_format import ego_motion, from_ego, to_ego
from .env import EGO_COLOUR, SCENARIOS, ego_frame_image, make_env, on_road
from .expert import bicycle_steering, expert_future, install_expert, route_ahead
from .oracle import OracleChoice

FRAME_S = 0.5  # camera frames at 2 Hz


POLICIES = ("model", "expert", "expert_plans", "oracle", "constant_velocity")  # the closed loop's


def pure_pursuit(path: np.ndarray, speed: float, length: float, elapsed: int = 0) -> tuple[float, float]:
    """A plan's positions (40, 2+), 0.1 .. 4.0 s after it was made, seen from the car now (its
    ego frame: x forward, y left), ``elapsed`` steps after it was made -> (acceleration m/s^2,
    steering angle rad, left positive) for highway-env's kinematic bicycle of this length: steer
    on the circle through the car and the plan's first point one look-ahead away (among those not
    yet due and ahead of the car), and hold the plan's speed 0.5 s from now."""
    xy = np.asarray(path, dtype=np.float64)[:, :2]
    ahead = xy[min(elapsed, len(xy) - 1) :]
    ahead = ahead[ahead[:, 0] > 0.0] if (ahead[:, 0] > 0.0).any() else ahead[-1:]
    dist = np.hypot(ahead[:, 0], ahead[:, 1])
    look = max(6.0, 0.8 * speed)  # shorter, and the slip's feedback sets the wheel swinging each step
    x, y = ahead[int(np.argmax(dist >= look))] if (dist >= look).any() else ahead[-1]
    ld = max(np.hypot(x, y), 1e-3)
    steer = bicycle_steering(2.0 * y / ld**2, length)
    k = min(elapsed + 5, len(xy) - 1)
    v_target = float(np.hypot(*(xy[k] - xy[k - 1])) / 0.1)  # the plan's speed 0.5 s from now
    return float(np.clip((v_target - speed) / 0.5, -5.0, 5.0)), float(np.clip(steer, -np.pi / 4, np.pi / 4))


class PlanFollower:
    """At the wheel of highway-env's action-steered ego: a plan every 0.5 s, and a pure-pursuit
    and speed controller following it in between. The plan is kept where it was made (in the
    world) and followed from where the car really is at each step, so a step the bicycle does not
    quite take is corrected at the next. Subclasses say where the plans come from."""

    def __init__(self, route: list) -> None:
        self.route = route
        self.path, self.plan_step = None, 0  # the plan's positions in the world, the step it was made

    def observe(self, vehicle, frame: np.ndarray | None = None) -> None:
        """Every step, before acting: the car now, and the camera frame where one was taken."""

    def plan(self, road, vehicle) -> np.ndarray:
        """A plan (40, 2+) from the car's present state, in its ego frame."""
        raise NotImplementedError

    def act(self, road, vehicle, step: int, replan: bool) -> np.ndarray:
        """highway-env's normalised (acceleration, steering) action for this step."""
        if replan or self.path is None:
            poses = self.plan(road, vehicle)
            self.path, self.plan_step = from_ego(poses[:, :2], vehicle.position, vehicle.heading), step
        # seen along the way the car moves: the bicycle's centre slips off its heading by
        # beta = atan(tan(steering) / 2), 0.1 rad in a 20 m curve, as much as a 4 m look-ahead's aim
        beta = np.arctan(0.5 * np.tan(vehicle.action.get("steering", 0.0)))
        path = to_ego(self.path, vehicle.position, vehicle.heading + beta)
        acc, steer = pure_pursuit(path, vehicle.speed, vehicle.LENGTH, step - self.plan_step)
        # highway-env steers clockwise on its y-down screen: positive is to the ego's right
        return np.array([acc / 5.0, -steer / (np.pi / 4)], dtype=np.float32)


class SceneDriver(PlanFollower):
    """Plans from what a user of the model has at each replan: the last camera frames (one every
    0.5 s, at the model's size), the ego motion over the last steps and the route's command."""

    def __init__(self, cfg, route: list) -> None:
        super().__init__(route)
        self.cfg = cfg
        self.frames: deque = deque(maxlen=cfg.n_context_frames)  # ``frame_input`` of each, oldest first
        self.past: deque = deque(maxlen=3)  # (position, heading) of the last steps, the current last

    def frame_input(self, frame: np.ndarray):
        """What is kept of a camera frame (H, W, 3) at the model's size: the frame itself."""
        return frame

    def observe(self, vehicle, frame: np.ndarray | None = None) -> None:
        self.past.append((vehicle.position.copy(), vehicle.heading))
        if frame is not None:
            self.frames.append(self.frame_input(resized(frame[None], self.cfg)[0]))

    def motion(self, road, vehicle) -> tuple[np.ndarray, np.ndarray, float, str]:
        """Velocity, acceleration (ego frame), yaw rate and the navigation command now."""
        velocity, acceleration, yaw_rate = ego_motion(
            np.stack([p for p, _ in self.past]), np.array([h for _, h in self.past][1:])
        )
        return velocity, acceleration, yaw_rate, navigation_command(road, vehicle, self.route)


class ModelDriver(SceneDriver):
    """The model's plans: each camera frame tokenised by the checkpoint's tokenizer as it comes."""

    def __init__(self, engine, route: list, options: PlanOptions | None = None) -> None:
        super().__init__(engine.cfg, route)
        self.engine = engine
        self.options = options or PlanOptions(rounds=3)

    def frame_input(self, frame: np.ndarray) -> np.ndarray:
        return self.engine.encode_frames(frame[None])[0]

    def scene(self, road, vehicle) -> Scene:
        """What the model is asked at a replan: the last frames' tokens, the ego motion, the command."""
        velocity, acceleration, yaw_rate, command = self.motion(road, vehicle)
        return Scene(
            velocity=tuple(velocity),
            acceleration=tuple(acceleration),
            yaw_rate=yaw_rate,
            command=command,
            frame_tokens=np.stack(self.frames),
        )

    def plan(self, road, vehicle) -> np.ndarray:
        return self.engine.plan([self.scene(road, vehicle)], self.options)[0].samples[0].poses


class ExpertPlans(PlanFollower):
    """The expert's own plans: at each replan the simulator is forked and the IDM + MOBIL expert
    drives the copy 4 s from the car's state (``expert_future``). Driven by these, the
    closed loop measures what the controller alone loses."""

    def __init__(self, env, route: list, target_speed: float) -> None:
        super().__init__(route)
        self.env, self.target_speed = env, target_speed

    def plan(self, road, vehicle) -> np.ndarray:
        ego = np.array(expert_future(self.env, self.route, self.target_speed, frames=False).ego)
        xy = to_ego(ego[:, :2], vehicle.position, vehicle.heading)
        return np.concatenate([xy, np.repeat(xy[-1:], 40 - len(xy), axis=0)])  # held where the log ends


class OraclePlans(PlanFollower):
    """The oracle's plans (``oracle``): at each replan the best decision of the vocabulary by the
    scorer against the other cars' privileged next 4 s, its coarse trajectory followed by the
    model's controller. ``choice.history`` keeps every pick."""

    def __init__(self, env, route: list, target_speed: float, choice: OracleChoice) -> None:
        super().__init__(route)
        self.env, self.target_speed, self.choice = env, target_speed, choice

    def plan(self, road, vehicle) -> np.ndarray:
        return self.choice(self.env, self.route, self.target_speed)


def warmup_steps(cfg) -> int:
    """The steps the expert drives before a policy takes over: until the context frames fill."""
    return round((cfg.n_context_frames - 1) * FRAME_S / 0.1)


def drive(
    engine, scenario: str, seed: int, policy: str, seconds: float = 20.0, observer=None, make_driver=None, cfg=None
) -> dict:
    """One closed-loop episode. Every policy starts the same way: the expert drives the first
    second, while the model's context frames fill (the logs' scenes have that history too); then
    the policy takes the wheel: the model replanning every 0.5 s, the oracle's plans (``OraclePlans``)
    or the expert's own (``expert_plans``) followed by the model's controller, constant velocity holding speed and
    heading, or the expert going on. ``observer(env, step, frame)``, where given, sees every step
    before the policy acts (``frame``: the camera frame, every 0.5 s, else None).
    ``make_driver(env, route) -> PlanFollower`` puts another source of plans at the wheel (the
    policy name is then only its label; ``cfg``, the model's config, in place of ``engine``'s)."""
    if policy not in POLICIES and make_driver is None:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    cfg = cfg if cfg is not None else engine.cfg
    env, config = make_env(scenario)
    env.reset(seed=seed)
    u = env.unwrapped
    steered = u.vehicle  # follows the actions passed to step
    expert = install_expert(env, SCENARIOS[scenario].get("expert_speed"))
    route = list(expert.route or [])  # commands lead along the expert's route
    driver = None  # the expert and constant velocity need none: zero actions, for a car that ignores them or holds on
    if make_driver is not None:
        driver = make_driver(env, route)
    elif policy == "model":
        driver = ModelDriver(engine, route)
    elif policy == "expert_plans":
        driver = ExpertPlans(env, route, expert.target_speed)
    elif policy == "oracle":
        driver = OraclePlans(env, route, expert.target_speed, OracleChoice(DecisionVocabulary(cfg)))
    camera = policy == "model" or observer is not None or make_driver is not None
    warmup = warmup_steps(cfg)
    crashed = offroad = False
    dist, speeds, steps = 0.0, [], int(min(seconds, config["duration"]) / 0.1)
    for step in range(steps):
        if step == warmup and (policy != "expert" or make_driver is not None):
            take_over(env, steered)
        v = u.vehicle
        frame = ego_frame_image(env.render(), v.heading) if camera and step % 5 == 0 else None
        if driver is not None:
            driver.observe(v, frame)
        if observer is not None:
            observer(env, step, frame)
        action = np.zeros(2, dtype=np.float32)
        if driver is not None and step >= warmup:
            action = driver.act(u.road, v, step, replan=(step - warmup) % 5 == 0)
        _, _, terminated, truncated, _ = env.step(action)
        v = u.vehicle
        dist += v.speed * 0.1
        speeds.append(v.speed)
        crashed |= bool(v.crashed)
        offroad |= not on_road(u.road, v.position)
        if terminated or truncated or crashed:
            break
    env.close()
    return {
        "collision": crashed,
        "offroad": offroad,
        "progress_m": dist,
        "mean_speed": float(np.mean(speeds)),
        "seconds": len(speeds) * 0.1,
    }


def take_over(env, vehicle) -> None:
    """Put the action-steered ego back in the expert's place, in the expert's current state."""
    u = env.unwrapped
    expert = u.vehicle
    vehicle.position, vehicle.heading, vehicle.speed = expert.position.copy(), expert.heading, expert.speed
    vehicle.lane_index, vehicle.lane = expert.lane_index, expert.lane
    vehicle.color = EGO_COLOUR
    u.road.vehicles[u.road.vehicles.index(expert)] = vehicle
    u.controlled_vehicles[0] = vehicle


def resized(frames: np.ndarray, cfg) -> np.ndarray:
    from PIL import Image

    if frames.shape[1:3] == (cfg.image_height, cfg.image_width):
        return frames
    return np.stack(
        [np.asarray(Image.fromarray(f).resize((cfg.image_width, cfg.image_height), Image.BILINEAR)) for f in frames]
    )


def navigation_command(road, vehicle, route: list) -> str:
    """A navigation command from the road ahead: the heading change from the car's heading to the
    lane's heading 4 s of driving ahead, along the lanes the route takes (ego frame, counter-clockwise
    positive), thresholded as the logs' commands are made from the expert's own future heading."""
    index = vehicle.lane_index
    lane = road.network.get_lane(index)
    s, _ = lane.local_coordinates(vehicle.position)
    ahead = 4 * max(vehicle.speed, 1.0)
    route = route_ahead(route, index)
    for _ in range(20):  # walk onto the following lanes while the look-ahead runs past this one
        if s + ahead <= lane.length:
            break
        try:
            nxt = road.network.next_lane(
                index, route=route, position=lane.position(lane.length, 0.0), np_random=np.random.RandomState(0)
            )
        except (KeyError, ValueError):  # the road ends here
            break
        if nxt is None or tuple(nxt) == tuple(index):
            break
        ahead -= max(lane.length - s, 0.0)
        index, lane, s = nxt, road.network.get_lane(nxt), 0.0
    turn = -((lane.heading_at(s + ahead) - vehicle.heading + np.pi) % (2 * np.pi) - np.pi)
    return "left" if turn > 0.35 else "right" if turn < -0.35 else "straight"
