"""DAgger logs: the expert forked from the states a model drives into, in highway-env."""

import json

import numpy as np
import pytest
import torch

from training.log_format import Episode, scene_at, to_ego
from training.scoring import rank

pytest.importorskip("highway_env")

from training import dagger, train  # noqa: E402
from training.sim import driver as sim_driver  # noqa: E402
from training.sim import env as sim_env  # noqa: E402
from training.sim import expert as sim_expert  # noqa: E402
from training.sim import forks as sim_forks  # noqa: E402
from training.sim.oracle import OracleChoice, privileged_scene  # noqa: E402


def _lane_offset(vehicle) -> tuple[float, float]:
    """(lateral offset m, heading off the lane rad) of a vehicle in its lane."""
    lane = vehicle.road.network.get_lane(vehicle.lane_index)
    s, lat = lane.local_coordinates(vehicle.position)
    return lat, float((vehicle.heading - lane.heading_at(s) + np.pi) % (2 * np.pi) - np.pi)


def test_the_expert_fork_recovers_and_leaves_the_simulator_alone():
    """From a car 1.5 m off its lane centre and turned 0.1 rad away, the forked expert drives back
    to the lane's centre and direction within 4 s, at the target speed it is given; the simulator
    it was forked from has not moved."""
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=4)
    u = env.unwrapped
    car = u.vehicle  # the action-steered ego
    lane = u.road.network.get_lane(car.lane_index)
    s, _ = lane.local_coordinates(car.position)
    car.position = lane.position(s, 1.5)
    car.heading = lane.heading_at(s) + 0.1
    before = [(o.position.copy(), o.speed) for o in u.road.vehicles]
    t = u.time
    rows = sim_expert.expert_future(env, [], target_speed=20.0)
    assert u.time == t and all(
        np.array_equal(o.position, p) and o.speed == v for o, (p, v) in zip(u.road.vehicles, before, strict=True)
    )
    ego = np.array(rows.ego)
    assert len(ego) == 40 and len(rows.frames) == len(rows.drivable) == 8
    assert rows.frames[0].std() > 5  # a real render of the fork
    lat, dh = _lane_offset(_at(u, ego[-1]))
    assert abs(lat) < 0.5 and abs(dh) < 0.03
    assert abs(ego[-1, 5] - 20.0) < 2.0
    env.close()


def test_a_keep_lane_fork_stays_in_its_lane_where_mobil_would_leave_it():
    """Behind a car 10 m/s slower, 30 m ahead in its lane, with the lane to its left free, the
    forked expert overtakes by MOBIL (more than 3 m sideways within 4 s); with ``lane_change``
    off it stays within 0.5 m of its lane's centre and brakes behind the slow car instead."""
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=4)
    u = env.unwrapped
    car = u.vehicle
    lane_index = ("0", "1", 2)
    lane = u.road.network.get_lane(lane_index)
    car.position, car.heading, car.speed = lane.position(100.0, 0.0), lane.heading_at(100.0), 25.0
    car.lane_index, car.lane = lane_index, lane
    slow = u.road.vehicles[-1]
    slow.position, slow.heading, slow.speed = lane.position(130.0, 0.0), lane.heading_at(130.0), 15.0
    slow.target_speed, slow.lane_index, slow.lane, slow.target_lane_index = 15.0, lane_index, lane, lane_index
    u.road.vehicles = [car, slow]
    sideways = {}
    for lane_change in (True, False):
        ego = np.array(sim_expert.expert_future(env, [], target_speed=25.0, frames=False, lane_change=lane_change).ego)
        sideways[lane_change] = np.abs(ego[:, 1] - car.position[1]).max()
        if not lane_change:
            assert ego[-1, 5] < 20.0  # braking behind the slow car
    env.close()
    assert sideways[True] > 3.0 and sideways[False] < 0.5, sideways


def _at(u, row):
    """A probe vehicle at a logged pose (for its lane coordinates)."""
    from highway_env.vehicle.kinematics import Vehicle

    return Vehicle(u.road, row[:2], heading=row[2], speed=row[5])


@pytest.fixture(scope="module")
def forks(tmp_path_factory, engine):
    """One DAgger episode of a (random, test-preset) model on merge: 4 s, the model driving from
    1 s on, a fork at 2 s and at 3 s."""
    root = tmp_path_factory.mktemp("dagger")
    dagger._engine = engine
    torch.manual_seed(0)
    scenario, seed, outcome = dagger._job(("merge", 2, str(root), 4.0, 1.0, False, True))
    assert dagger._job(("merge", 2, str(root), 4.0, 1.0, False, True))[2] is None  # done: skipped on resume
    return root, outcome


def test_each_fork_is_a_log_with_one_scene_at_the_takeover(forks):
    """A fork's log holds the model's last second (its steps marked) and then the expert's 4 s:
    exactly one scene is cut from it, at the moment the expert took over, with the expert's
    future as its label; consecutive forks agree on the model's own run (a fork does not
    disturb it) and part where the expert takes over."""
    root, outcome = forks
    files = sorted((root / "train").glob("merge-00002-*.npz"))
    assert outcome["forks"] == len(files) == 2 and [f.stem[-4:] for f in files] == ["0020", "0030"]
    rollout = json.loads(dagger.rollout_path(root, "merge", 2).read_text())
    assert rollout["forks"] == 2 and rollout["checkpoint"] == dagger._engine.checkpoint_id
    eps = [Episode.load(f) for f in files]
    for ep in eps:
        assert ep.meta["split"] == "train" and ep.meta["dagger"]["fork_step"] == int(ep.path.stem[-4:])
        assert len(ep.ego) == 51 and list(ep.frame_steps) == list(range(0, 51, 5)) and ep.frames.std() > 5
        assert ep.perturbed[:10].all() and not ep.perturbed[10:].any()
        assert [f for f in range(len(ep.frame_steps)) if scene_at(ep, f) is not None] == [2]
        rec = scene_at(ep, 2)
        expert = to_ego(ep.ego[11:51, :2], ep.ego[10, :2], ep.ego[10, 2])
        assert rec.step == 10 and np.allclose(rec.future[:, :2], expert)
    a, b = eps[0], eps[1]  # forks at steps 20 and 30: b's first rows are the model's steps 20-30
    assert np.allclose(b.ego[0], a.ego[10]) and np.array_equal(b.frames[0], a.frames[2])
    assert not np.allclose(b.ego[1:11], a.ego[11:21])  # the model's steps are not the expert's


def test_sampling_shares_per_source(tmp_path):
    """``train --mix``: scenes drawn from each data source at the shares asked, uniformly within."""
    n = 100
    source = np.r_[np.zeros(90), np.ones(10)].astype(np.int16)
    z = {
        "frame": np.zeros(n),
        "ctx_tokens": np.zeros((n, 3, 4), np.int16),
        "fut_tokens": np.zeros((n, 4, 4), np.int16),
        "ego": np.zeros((n, 5)),
        "command": np.zeros(n, np.int64),
        "future": np.zeros((n, 40, 3)),
        "accel": np.zeros((n, 40, 2)),
        "ids": np.zeros((n, 40, 4), np.int64),
        "weights": np.full((n, 40, 4), 0.25),
        "decision": np.zeros(n, np.int64),
        "source": source,
        "sources": np.array(["data/logs", "data/dagger/v2"]),
    }
    np.savez(tmp_path / "s.npz", **z)
    scenes = train.Scenes(tmp_path / "s.npz")
    assert scenes.sampling_weights(None) is None
    w = scenes.sampling_weights([0.5, 0.5])
    assert np.isclose(float(w[source == 1].sum()), 0.5) and np.allclose(w[source == 1], w[90])
    draws = torch.multinomial(w, 20000, replacement=True, generator=torch.Generator().manual_seed(0))
    assert abs(float((draws >= 90).float().mean()) - 0.5) < 0.02
    with pytest.raises(ValueError, match="2 sources"):
        scenes.sampling_weights([1.0])
    z["source"] = np.zeros(n, np.int16)
    np.savez(tmp_path / "s.npz", **z)
    with pytest.raises(ValueError, match="which has none"):
        train.Scenes(tmp_path / "s.npz").sampling_weights([0.5, 0.5])

    # --brake-weight: braking scenes drawn k times as often within their source, the shares kept
    z["source"] = source
    z["accel"][:10, :, 0] = -1.0  # 10 of the logs' 90 brake
    z["accel"][10:20, :, 0] = -0.4  # gently: not braking
    z["accel"][95:, :20, 0] = -2.0  # 5 of the other source's 10: a mean of -1.0
    np.savez(tmp_path / "s.npz", **z)
    scenes = train.Scenes(tmp_path / "s.npz")
    assert scenes.braking().nonzero().flatten().tolist() == [*range(10), *range(95, 100)]
    w = scenes.sampling_weights([0.5, 0.5], brake_weight=4.0)
    assert np.isclose(float(w[source == 1].sum()), 0.5) and np.isclose(float(w[source == 0].sum()), 0.5)
    assert np.isclose(float(w[0] / w[10]), 4.0) and np.isclose(float(w[99] / w[90]), 4.0)
    assert np.allclose(scenes.sampling_weights([0.5, 0.5], brake_weight=1.0), scenes.sampling_weights([0.5, 0.5]))
    alone = scenes.sampling_weights(None, brake_weight=4.0)  # no mix: uniform over all, braking x4
    assert np.isclose(float(alone[0] / alone[50]), 4.0) and np.isclose(float(alone[99] / alone[50]), 4.0)
    with pytest.raises(ValueError, match="positive"):
        scenes.sampling_weights([0.5, 0.5], brake_weight=0.0)


def test_route_ahead():
    route = [("a", "b", 0), ("b", "c", 0), ("c", "d", 0)]
    assert sim_expert.route_ahead(route, ("b", "c", 1)) == route[1:]
    assert sim_expert.route_ahead(route, ("x", "y", 0)) == route


def test_forks_only_on_the_road_unless_asked():
    """At a due step, a car off the road is not forked (the default), and is with ``off_road``."""
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=4)
    u = env.unwrapped
    car = u.vehicle
    lane = u.road.network.get_lane(car.lane_index)
    s, _ = lane.local_coordinates(car.position)
    out = {}
    for off_road in (False, True):
        sim_expert.install_expert(env)  # the expert's route and speed are the recorder's
        rec = sim_forks.ForkRecorder(warmup=10, fork_every=10, off_road=off_road)
        for step in range(21):
            if step == 10:
                sim_driver.take_over(env, car)
            if step == 20:
                car.position = lane.position(s, -12.0)  # beyond the leftmost lane's edge
                assert not sim_env.on_road(u.road, car.position)
            rec(env, step, np.zeros((128, 256, 3), np.uint8) if step % 5 == 0 else None)
        out[off_road] = len(rec.forks)
    env.close()
    assert out == {False: 0, True: 1}


def test_the_controller_follows_the_experts_plans_round_the_racetrack():
    """Fed the expert's own plans, replanned every 0.5 s as the model's are, the closed loop's
    controller keeps the car on the racetrack through its curves for 15 s, steadily (following
    each plan from where the car really is; from where the plan said it would be, it swung
    +-2 m across the lane and left the track after 5.4 s)."""
    env, _ = sim_env.make_env("racetrack")
    env.reset(seed=20)
    u = env.unwrapped
    car = u.vehicle
    expert = sim_expert.install_expert(env, 7.0)
    for _ in range(10):
        env.step(np.zeros(2, dtype=np.float32))
    driver = sim_driver.ExpertPlans(env, list(expert.route or []), expert.target_speed)
    sim_driver.take_over(env, car)
    offsets = []
    for step in range(150):
        env.step(driver.act(u.road, car, step, replan=step % 5 == 0))
        assert sim_env.on_road(u.road, car.position) and not car.crashed, step
        offsets.append(_lane_offset(car)[0])
    env.close()
    assert np.abs(np.diff(offsets)).mean() < 0.1  # no swinging from step to step


def test_on_road_is_on_any_lane():
    """Off-road means off every lane of the network: 2.1 m left of the roundabout entry's centre,
    where it meets the ring, the car is on the lane beside it, though highway-env's nearest-lane
    check says otherwise; 12 m left of the entry, before the ring, it is off the road."""
    env, _ = sim_env.make_env("roundabout")
    env.reset(seed=30)
    net = env.unwrapped.road.network
    lane = net.get_lane(("ses", "se", 0))
    beside, out = lane.position(lane.length, -2.1), lane.position(5.0, -12.0)
    nearest = net.get_lane(net.get_closest_lane_index(beside, lane.heading_at(lane.length)))
    assert not nearest.on_lane(beside)
    assert sim_env.on_road(env.unwrapped.road, beside) and not sim_env.on_road(env.unwrapped.road, out)
    assert sim_env.on_road(env.unwrapped.road, lane.position(5.0, 0.0))
    env.close()


def test_drive_with_the_experts_plans(engine):
    """The closed loop's ``expert_plans`` policy: the controller drives merge on the expert's own
    plans, on the road and without a collision; an unknown policy is refused."""
    out = sim_driver.drive(engine, "merge", 2, "expert_plans", seconds=4.0)
    assert not out["collision"] and not out["offroad"] and out["seconds"] == 4.0 and out["mean_speed"] > 15
    with pytest.raises(ValueError, match="policy"):
        sim_driver.drive(engine, "merge", 2, "autopilot", seconds=1.0)


def test_the_oracle_follows_the_best_decision_against_the_privileged_future(engine):
    """The ``oracle`` policy: at each replan the scene it judges holds the other cars now and over
    the next 4 s and the expert's own path, without moving the simulator; it drives merge on the
    road and without a collision, picking the best-ranked decision of the vocabulary."""
    env, _ = sim_env.make_env("merge")
    env.reset(seed=2)
    expert = sim_expert.install_expert(env)
    for _ in range(10):
        env.step(np.zeros(2, dtype=np.float32))
    u = env.unwrapped
    before = (u.vehicle.position.copy(), u.time)
    scene = privileged_scene(env, list(expert.route or []), expert.target_speed)
    assert np.array_equal(u.vehicle.position, before[0]) and u.time == before[1]  # a fork: nothing moved
    assert scene.agents.shape[0] == 41 and scene.reference.shape == (40, 3)
    assert 0 < scene.reference[-1, 0] and np.isfinite(scene.agents[:, 0, :2]).all()  # a car near, every step
    choice = OracleChoice(engine.decisions)
    plan = choice(env, list(expert.route or []), expert.target_speed)
    ranks = rank(engine.decisions.trajectories(float(u.vehicle.speed)), scene)
    assert plan.shape == (40, 3) and choice.history[-1]["score"] == pytest.approx(ranks.max())
    env.close()
    out = sim_driver.drive(engine, "merge", 2, "oracle", seconds=4.0)
    assert not out["collision"] and not out["offroad"] and out["mean_speed"] > 15
