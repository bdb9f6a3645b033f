"""Recovery data (pushes on the expert) and the closed loop's controller, command and ego state,
against highway-env's own vehicles."""

import json

import numpy as np
import pytest

from training.log_format import RASTER, Episode, scene_at, to_ego

highway_env = pytest.importorskip("highway_env")

from training import collect  # noqa: E402
from training.sim import driver as sim_driver  # noqa: E402
from training.sim import env as sim_env  # noqa: E402
from training.sim import expert as sim_expert  # noqa: E402


def test_perturbations_are_deterministic_sparse_and_bounded():
    yaw, acc = sim_expert.perturbations(3, 400)
    again = sim_expert.perturbations(3, 400)
    assert np.array_equal(yaw, again[0]) and np.array_equal(acc, again[1])
    assert not np.array_equal(yaw, sim_expert.perturbations(4, 400)[0])
    pushed = (yaw != 0) | (acc != 0)
    assert 0.05 < pushed.mean() < 0.35 and not pushed[:30].any()  # the first 3 s are clean
    assert np.all((np.abs(yaw[yaw != 0]) >= 0.1) & (np.abs(yaw[yaw != 0]) <= 0.3))
    assert np.all((np.abs(acc[acc != 0]) >= 1.5) & (np.abs(acc[acc != 0]) <= 3.0))
    assert not ((yaw != 0) & (acc != 0)).any()
    gentle, _ = sim_expert.perturbations(3, 400, scale=0.3)
    assert np.allclose(gentle, 0.3 * yaw)


def _drive(yaw_rate: float, acceleration: float, steps: int = 10):
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=5)
    expert = sim_expert.install_expert(env)
    start, heading, speed = expert.position.copy(), expert.heading, expert.speed
    for _ in range(steps):
        sim_expert.push(expert, yaw_rate, acceleration)
        env.step(np.zeros(2, dtype=np.float32))
    moved = to_ego(expert.position, start, heading)
    turned = -((expert.heading - heading + np.pi) % (2 * np.pi) - np.pi)  # ego frame, left positive
    env.close()
    return moved, turned, expert.speed - speed


def test_a_push_turns_the_expert_left_and_speeds_it_up():
    """A positive yaw-rate push turns the car left (ego frame) at about that rate; an acceleration
    push adds speed; without a push the expert keeps its lane."""
    _, turned_clean, dv_clean = _drive(0.0, 0.0)
    moved, turned, _ = _drive(0.2, 0.0)
    assert abs(turned_clean) < 0.02
    assert np.isclose(turned - turned_clean, 0.2, atol=0.03) and moved[1] > 1.0  # 1 s at 0.2 rad/s
    _, _, dv = _drive(0.0, 2.0)
    assert dv - dv_clean > 1.0  # the IDM brakes against part of it


def test_lead_brakes_are_deterministic_sparse_and_bounded():
    brake = sim_expert.lead_brakes(3, 400)
    assert np.array_equal(brake, sim_expert.lead_brakes(3, 400))
    assert not np.array_equal(brake, sim_expert.lead_brakes(4, 400))
    on = brake != 0
    assert not on[:30].any() and 0.1 < on.mean() < 0.5  # the first 3 s are clean
    assert np.all((brake[on] >= 2.0) & (brake[on] <= 4.5))
    starts = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    ends = np.flatnonzero(on[:-1] & ~on[1:]) + 1
    lengths = ends - starts[: len(ends)]
    assert len(starts) >= 3 and np.all((lengths >= 15) & (lengths <= 30))  # 1.5-3 s each


def test_a_braked_lead_slows_at_that_rate_and_the_expert_brakes_behind_it():
    """A brake holds the car ahead at that deceleration against its own IDM, which would speed
    it back up; the expert, closer than it wants, brakes behind it; releasing hands the car back
    to its IDM."""
    env, _ = sim_env.make_env("highway-dense")
    env.reset(seed=602)
    u = env.unwrapped
    expert = sim_expert.install_expert(env)
    expert.TIME_WANTED = 0.6
    for _ in range(50):  # close up to the short time gap
        env.step(np.zeros(2, dtype=np.float32))
    lead = sim_expert.car_ahead(u.road, expert)
    assert lead is not None and np.linalg.norm(lead.position - expert.position) < 60.0
    lead_speed, expert_speed = lead.speed, expert.speed
    for _ in range(20):
        sim_expert.push(lead, 0.0, 0.0, 3.0)
        env.step(np.zeros(2, dtype=np.float32))
    assert np.isclose(lead_speed - lead.speed, 6.0, atol=0.3)  # 2 s at 3 m/s^2
    assert expert_speed - expert.speed > 1.0 and not expert.crashed
    sim_expert.push(lead, 0.0, 0.0)
    slowest = lead.speed
    for _ in range(20):
        env.step(np.zeros(2, dtype=np.float32))
    env.close()
    assert lead.speed > slowest + 1.0


def test_a_lead_brake_log_records_its_events_headway_and_speed(tmp_path):
    """With --lead-brake, --headway and --speed-range the log's meta holds the events that found a
    car ahead (step, deceleration), the expert's time gap and its speed, each drawn from its range
    and the same again for the seed; nothing of the expert is marked pushed, so its scenes are
    labels."""
    options = {"lead_brake": True, "headway": (0.6, 1.5), "speed_range": (17.0, 19.0)}
    job = ("highway-dense", 602, str(tmp_path), options)
    collect._job(job)
    ep = Episode.load(collect.episode_path(tmp_path, "highway-dense", 602))
    assert 0.6 <= ep.meta["headway_s"] <= 1.5 and ep.meta["headway_drawn"] and ep.meta["lead_brakes"]
    assert 17.0 <= ep.meta["drawn_speed"] <= 19.0 and np.isclose(ep.ego[0, 5], ep.meta["drawn_speed"])
    brake = sim_expert.lead_brakes(602, len(ep.ego))
    for step, decel in ep.meta["lead_brakes"]:
        assert np.isclose(decel, brake[step], atol=0.01)
    assert not ep.perturbed.any()
    assert collect._job(job)[2] == -1  # written: skipped on resume
    again = collect.run_episode("highway-dense", 602, **options)
    assert np.array_equal(again["ego"], ep.ego)


def _episode(n: int = 101, pushed=()) -> Episode:
    """A straight drive at 10 m/s with no one around, frames every 5 steps."""
    t = np.arange(n) * 0.1
    ego = np.stack([10 * t, np.zeros(n), np.zeros(n), np.full(n, 10.0), np.zeros(n), np.full(n, 10.0)], 1)
    perturbed = np.zeros(n, dtype=bool)
    perturbed[list(pushed)] = True
    steps = np.arange(0, n, 5)
    raster = np.packbits(np.ones(RASTER["raster_nx"] * RASTER["raster_ny"], dtype=bool))
    meta = {**RASTER, "perturbed": bool(pushed)}
    return Episode(
        path=__import__("pathlib").Path("straight-00002.npz"),
        meta=json.loads(json.dumps(meta)),
        ego=ego,
        agents=np.full((n, 1, 6), np.nan, dtype=np.float32),
        crashed=np.zeros(n, dtype=bool),
        perturbed=perturbed,
        frame_steps=steps,
        frames=np.zeros((len(steps), 8, 8, 3), dtype=np.uint8),
        drivable=np.stack([raster] * len(steps)),
    )


def test_no_scene_has_a_push_in_its_future():
    """Scenes whose 4 s future holds a pushed step are skipped; the ones after the push (the
    recovery) and before its window stay."""
    clean, pushed = _episode(), _episode(pushed=range(50, 55))
    kept = [f for f in range(len(clean.frame_steps)) if scene_at(clean, f) is not None]
    assert kept == list(range(2, 13))
    left = [f for f in range(len(pushed.frame_steps)) if scene_at(pushed, f) is not None]
    assert left == [2, 11, 12]  # step 10 (its future 10..49 ends before the push) and steps 55, 60
    rec = scene_at(pushed, 11)
    assert np.allclose(rec.future[-1, :2], [40.0, 0.0])


def test_pure_pursuit_follows_a_circle_in_the_simulator():
    """The controller's steering (left positive, negated for highway-env's clockwise steering)
    keeps highway-env's bicycle on a 40 m circle to the left."""
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=3)
    u = env.unwrapped
    car = u.vehicle
    car.speed = 10.0
    start, heading, radius = car.position.copy(), car.heading, 40.0
    for _ in range(30):
        pos = to_ego(car.position, start, heading)
        yaw = -((car.heading - heading + np.pi) % (2 * np.pi) - np.pi)
        angles = np.arctan2(pos[0], radius - pos[1]) + np.linspace(0.025, 1.0, 40)
        ahead = np.stack([radius * np.sin(angles), radius - radius * np.cos(angles)], 1) - pos
        c, s = np.cos(yaw), np.sin(yaw)
        plan = np.stack([c * ahead[:, 0] + s * ahead[:, 1], -s * ahead[:, 0] + c * ahead[:, 1], np.zeros(40)], 1)
        _, steer = sim_driver.pure_pursuit(plan, car.speed, car.LENGTH)
        assert steer > 0
        env.step(np.array([0.0, -steer / (np.pi / 4)], dtype=np.float32))
    pos = to_ego(car.position, start, heading)
    env.close()
    assert pos[1] > 8.0 and abs(np.hypot(pos[0], pos[1] - radius) - radius) < 1.0


def test_ego_motion_from_positions():
    """Velocity, acceleration and yaw rate from the last positions: on a 20 m circle at 8 m/s the
    acceleration points to the centre at v^2 / R; braking on a straight line shows as -a_x."""
    from training.log_format import ego_motion

    r, v, dt = 20.0, 8.0, 0.1
    ang = v * dt / r * np.arange(3)  # highway-env world: y down, headings clockwise
    xy = np.stack([r * np.sin(ang), r - r * np.cos(ang)], 1)
    heading = ang[:2] + v * dt / r / 2  # the directions of the two chords
    vel, acc, yaw = ego_motion(xy, heading)
    assert np.isclose(np.linalg.norm(vel), 2 * r * np.sin(v * dt / r / 2) / dt, rtol=1e-6)
    assert np.isclose(acc[1], -(v**2) / r, rtol=0.02) and abs(acc[0]) < 0.1  # clockwise: to the right
    assert np.isclose(yaw, -v / r)
    x = np.array([0.0, 1.0, 1.9])  # 10 m/s, then 9 m/s
    vel, acc, yaw = ego_motion(np.stack([x, np.zeros(3)], 1), np.zeros(2))
    assert np.allclose(vel, [9.0, 0.0]) and np.allclose(acc, [-10.0, 0.0]) and yaw == 0.0


def test_closed_loop_command():
    """On a straight highway the command is straight; in the roundabout the route's lanes ahead
    turn."""
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=1)
    u = env.unwrapped
    assert sim_driver.navigation_command(u.road, u.vehicle, []) == "straight"
    env.close()
    env, _ = sim_env.make_env("roundabout")
    env.reset(seed=0)
    u = env.unwrapped
    expert = sim_expert.install_expert(env)
    route = list(expert.route or [])
    commands = set()
    for _ in range(120):
        commands.add(sim_driver.navigation_command(u.road, u.vehicle, route))
        env.step(np.zeros(2, dtype=np.float32))
    env.close()
    assert commands & {"left", "right"}


def test_from_ego_inverts_to_ego():
    from training.log_format import from_ego

    rng = np.random.default_rng(0)
    world, ego, heading = rng.normal(0, 50, (20, 2)), rng.normal(0, 50, 2), 2.3
    local = to_ego(world, ego, heading)
    assert np.allclose(from_ego(local, ego, heading), world)
    # heading 0: forward is world +x, left is world -y (highway-env y points right)
    assert np.allclose(from_ego([[1.0, 0.0], [0.0, 1.0]], ego, 0.0) - ego, [[1.0, 0.0], [0.0, -1.0]])


def test_the_default_tokenizer_keeps_the_cars_offset_in_its_lane():
    """The camera as the closed loop renders it, the car moved sideways in its lane by 0.5 and 1 m
    (2 and 4 px at 4 px/m): the committed default's VQ reconstructions move the lane markings as
    the rendered frames do, to a pixel, so the offset the plans must correct is in the tokens."""
    from model_core import load_checkpoint
    from service.settings import DEFAULT_CHECKPOINT

    engine = load_checkpoint(DEFAULT_CHECKPOINT)
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=5)
    car = env.unwrapped.vehicle
    y0 = car.position[1]

    def frame(offset: float) -> np.ndarray:
        car.position[1] = y0 + offset
        return sim_driver.resized(sim_env.ego_frame_image(env.render(), car.heading)[None], engine.cfg)

    def markings(img: np.ndarray) -> np.ndarray:  # brightness across the road, 19-48 m ahead
        p = img[0, :, 140:].astype(float).mean(axis=(1, 2))
        return p - p.mean()

    def shift(img: np.ndarray, ref: np.ndarray) -> int:
        return max(range(-8, 9), key=lambda lag: float(np.dot(np.roll(markings(ref), lag), markings(img))))

    base = frame(0.0)
    base_rec = engine.decode_frames(engine.encode_frames(base))
    for offset in (-1.0, -0.5, 0.5, 1.0):
        img = frame(offset)
        rendered = shift(img, base)
        assert rendered == -round(4 * offset)  # the car right (highway-env's +y): the road moves left
        assert abs(shift(engine.decode_frames(engine.encode_frames(img)), base_rec) - rendered) <= 1
    env.close()
