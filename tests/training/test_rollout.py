"""Plans driven in a copy of the simulator (``sim.rollout``) from a fork's snapshot."""

import numpy as np
import pytest
import torch

from model_core import ModelConfig, WorldActionModel, build_model
from training.log_format import to_ego

pytest.importorskip("highway_env")

from training.grpo import sampling as grpo_sampling  # noqa: E402
from training.grpo import states as grpo_states  # noqa: E402
from training.sim import driver as sim_driver  # noqa: E402
from training.sim import env as sim_env  # noqa: E402
from training.sim import expert as sim_expert  # noqa: E402
from training.sim import forks as sim_forks  # noqa: E402
from training.sim.rollout import drive_plan  # noqa: E402

SLOW_AHEAD_M, SLOW_SPEED = 30.0, 8.0


@pytest.fixture(scope="module")
def fork():
    """A real fork: the expert drives highway-sparse for a second, the action-steered car takes
    over (holding on) and, just before the fork a second later, a car is put 30 m ahead of it in its
    lane at 8 m/s. Returns (the fork, the ego's world positions of the forked expert's 4 s, its
    (position, heading) at the fork)."""
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=4)
    u = env.unwrapped
    car = u.vehicle
    sim_expert.install_expert(env)
    rec = sim_forks.ForkRecorder(warmup=10, fork_every=10)
    for step in range(21):
        if step == 10:
            sim_driver.take_over(env, car)
        if step == 20:
            lane = u.road.network.get_lane(car.lane_index)
            s, _ = lane.local_coordinates(car.position)
            other = next(v for v in u.road.vehicles if v is not car)
            other.position, other.heading = lane.position(s + SLOW_AHEAD_M, 0.0), lane.heading_at(s + SLOW_AHEAD_M)
            other.speed = other.target_speed = SLOW_SPEED
            other.lane_index, other.lane, other.target_lane_index = car.lane_index, lane, car.lane_index
        rec(env, step, np.zeros((128, 256, 3), np.uint8) if step % 5 == 0 else None)
        if step < 20:
            env.step(np.zeros(2, np.float32))
    (f,) = rec.forks
    pose = (car.position.copy(), float(car.heading))
    env.close()
    return f, f["ego"][11:51, :2], pose


def _ego_plan(world_xy, pose) -> np.ndarray:
    xy = to_ego(world_xy, *pose)
    return np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)


def _straight(speed: float, lateral: float = 0.0) -> np.ndarray:
    t = np.arange(1, 41) * 0.1
    return np.stack([speed * t, np.linspace(0, lateral, 40), np.zeros(40)], axis=1)


def test_a_plan_is_driven_from_the_forks_snapshot(fork):
    """From the fork's snapshot: the forked expert's own path (it slows behind the slow car) drives
    clear; holding speed straight on runs into the slow car; 20 m to the left leaves the road. The
    same plan drives the same way twice."""
    f, expert_xy, pose = fork
    snap = f["sim"].tobytes()
    speed = float(np.hypot(*f["ego"][10, 3:5]))
    expert = drive_plan(snap, _ego_plan(expert_xy, pose))
    assert not expert["collision"] and not expert["offroad"]
    along = float(np.linalg.norm(np.diff(np.vstack([pose[0], expert_xy]), axis=0), axis=1).sum())
    assert expert["progress_m"] == pytest.approx(along, rel=0.1)
    hold = drive_plan(snap, _straight(speed))
    assert hold["collision"] and not hold["offroad"]
    assert hold["progress_m"] < SLOW_AHEAD_M + 8.0  # it stopped where it hit
    left = drive_plan(snap, _straight(speed, 20.0))
    assert left["offroad"]
    assert drive_plan(snap, _straight(speed, 20.0)) == left


def test_a_forks_state_keeps_the_snapshot_its_plans_drive_from(fork):
    """A GRPO state made from the fork keeps the fork's snapshot; the expert's plan, as the state's
    own action tokens integrate it, drives clear from there, and holding speed runs into the slow car."""
    f, _, _ = fork
    engine = WorldActionModel(build_model(ModelConfig.from_name("test"), seed=0))
    state = grpo_states.state_from_fork(engine, "highway-sparse", 4, f)
    assert state is not None and state.sim == f["sim"].tobytes()
    tokens = torch.as_tensor(state.expert)[None, None].long()
    expert_poses = grpo_sampling.token_poses(engine, tokens, [state])[0, 0]
    expert = drive_plan(state.sim, expert_poses)
    assert not expert["collision"] and not expert["offroad"]
    assert drive_plan(state.sim, _straight(float(np.hypot(*state.velocity))))["collision"]
