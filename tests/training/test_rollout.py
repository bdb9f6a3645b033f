"""Plans driven in a copy of the simulator (``sim.rollout``) and the GRPO reward that judges plans by it."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from model_core import ModelConfig, WorldActionModel, build_model
from training.logs import to_ego

pytest.importorskip("highway_env")

from training import grpo_sampling, grpo_states  # noqa: E402
from training.sim import driver as sim_driver  # noqa: E402
from training.sim import env as sim_env  # noqa: E402
from training.sim import expert as sim_expert  # noqa: E402
from training.sim import forks as sim_forks  # noqa: E402
from training.sim.rollout import drive_on, drive_plan  # noqa: E402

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


def test_the_simulated_reward_is_the_closed_loops_judgement(fork):
    """With ``simulate`` a plan's NC and DAC are what the simulator makes of it: the expert's own
    path scores, holding speed into the slow car is a collision (PDMS 0 minus the penalty), and
    without ``simulate`` the forks' scorer judges alone (no snapshot needed)."""
    f, _, _ = fork
    engine = WorldActionModel(build_model(ModelConfig.from_name("test"), seed=0))
    state = grpo_states.state_from_fork(engine, "highway-sparse", 4, f)
    assert state is not None and state.sim == f["sim"].tobytes()
    tokens = torch.as_tensor(state.expert)[None, None].long()
    expert_poses = grpo_sampling.token_poses(engine, tokens, [state])[0, 0]
    speed = float(np.hypot(*state.velocity))
    poses = np.stack([expert_poses, _straight(speed)])[None]
    simulated = grpo_sampling.rewards([state], poses, penalty=0.5, simulate=2.0)
    assert (
        simulated[0, 0] > 0.0
    )  # not penalised (its TTC and comfort, braking hard behind the slow car, are the scorer's)
    assert simulated[0, 1] == pytest.approx(-0.5)
    nc, dac = grpo_sampling.simulated([state], poses, 2.0)
    assert nc.tolist() == [[1.0, 0.0]] and dac.tolist() == [[1.0, 1.0]]
    same, failed = grpo_sampling.judged([state], poses, 0.5, 2.0)
    assert torch.equal(same, simulated) and failed.tolist() == [[0.0, 1.0]]
    no_snapshot = grpo_states.State(state.name, state.scene, state.scoring, state.velocity, state.expert)
    assert grpo_sampling.rewards([no_snapshot], poses, penalty=0.5).shape == (1, 2)
    with pytest.raises(ValueError, match="no simulator snapshot"):
        grpo_sampling.rewards([no_snapshot], poses, simulate=2.0)


class Scripted:
    """A policy for ``drive_on``: the test model's tokenizer, plans by a rule of the scene; it
    keeps every batch of scenes it was asked."""

    def __init__(self, engine, rule) -> None:
        self.engine, self.cfg, self.rule, self.calls = engine, engine.cfg, rule, []

    def encode_frames(self, frames):
        return self.engine.encode_frames(frames)

    def plan(self, scenes, options):
        self.calls.append(scenes)
        return [SimpleNamespace(samples=[SimpleNamespace(poses=self.rule(s))]) for s in scenes]


def _brake(scene) -> np.ndarray:
    """Straight on, braking at 6 m/s^2 to a stop."""
    v, t = float(np.hypot(*scene.velocity)), np.arange(1, 41) * 0.1
    x = np.where(t < v / 6.0, v * t - 3.0 * t**2, v * v / 12.0)
    return np.stack([x, np.zeros(40), np.zeros(40)], axis=1)


def _hold(scene) -> np.ndarray:
    return _straight(float(np.hypot(*scene.velocity)))


@pytest.fixture(scope="module")
def engine():
    return WorldActionModel(build_model(ModelConfig.from_name("test"), seed=0))


def test_the_policy_drives_on_after_the_plans_first_second(fork, engine):
    """The forked expert's path (slowing behind the slow car, changing lanes) followed 1 s: a
    policy that brakes on from there drives clear for 4 s, one that holds its speed and heading
    fails. The policy plans every 0.5 s from the rollout's own frames (the context first the
    state's, then rendered as the car moves), its first plan 1 s in."""
    f, expert_xy, pose = fork
    state = grpo_states.state_from_fork(engine, "highway-sparse", 4, f)
    snap, context = state.sim, state.scene.frame_tokens
    plan = _ego_plan(expert_xy, pose)
    braking, holding = Scripted(engine, _brake), Scripted(engine, _hold)
    (clear,) = drive_on(braking, [snap], [plan], [context], 1.0, 4.0)
    (failed,) = drive_on(holding, [snap], [plan], [context], 1.0, 4.0)
    assert not clear["collision"] and not clear["offroad"] and (failed["collision"] or failed["offroad"])
    assert len(braking.calls) == 8 and all(len(c) == 1 for c in braking.calls)  # at 1.0, 1.5, .. 4.5 s
    first = braking.calls[0][0]
    assert first.frame_tokens.shape == context.shape
    assert np.array_equal(first.frame_tokens[0], context[2])  # the snapshot's moment, then two of its own
    assert first.velocity[0] < float(np.hypot(*state.velocity)) - 2.0  # the expert had slowed for 1 s
    # in lockstep as apart: one batch while both drive (holding on into the slow car, then braking, collides)
    plans = [plan, _straight(float(np.hypot(*state.velocity)))]
    apart = [drive_on(Scripted(engine, _brake), [snap], [p], [context], 1.0, 4.0)[0] for p in plans]
    together = Scripted(engine, _brake)
    assert drive_on(together, [snap, snap], plans, [context, context], 1.0, 4.0) == apart
    assert apart[1]["collision"] and len(together.calls[0]) == 2 and len(together.calls[-1]) == 1
    # followed for its whole length the plan drives as ``drive_plan`` drives it alone
    (whole,) = drive_on(holding, [snap], [plan], [context], 4.0, 0.0)
    assert whole == drive_plan(snap, plan, after_s=0.0)
    with pytest.raises(ValueError, match="multiples"):
        drive_on(holding, [snap], [plan], [context], 0.3, 4.0)


def test_the_policys_rollouts_judge_a_group_once_per_distinct_plan(fork, engine):
    """``simulated`` with a policy: the group's plans alike drive once, the rewards are per plan."""
    f, _, _ = fork
    state = grpo_states.state_from_fork(engine, "highway-sparse", 4, f)
    _, expert_xy, pose = fork
    plan, hold = _ego_plan(expert_xy, pose), _hold(state.scene)
    policy = Scripted(engine, _brake)
    nc, dac = grpo_sampling.simulated([state], np.stack([plan, plan, hold])[None], 4.0, policy, 1.0)
    assert nc.tolist() == [[1.0, 1.0, 0.0]] and dac.tolist() == [[1.0, 1.0, 1.0]]
    assert len(policy.calls[0]) == 2  # two distinct plans
