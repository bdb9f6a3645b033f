import numpy as np
import pytest

from model_core import DecisionVocabulary, ModelConfig
from training.scoring import ScoringScene, box_corners, boxes_overlap, label_decision, score

T = np.arange(1, 41) * 0.1


def road_scene(agents=None, speed=10.0, half_width=6.0):
    """A straight road |y| <= half_width, optional agents given as (x0, y0, speed) moving along x."""
    xs = -10 + 0.5 * (np.arange(300) + 0.5)
    ys = -25 + 0.5 * (np.arange(100) + 0.5)
    raster = np.broadcast_to(np.abs(ys)[None] <= half_width, (len(xs), len(ys))).copy()
    ag = np.full((41, 4, 5), np.nan)
    for k, (x0, y0, v) in enumerate(agents or []):
        t = np.arange(41) * 0.1
        ag[:, k] = np.stack([x0 + v * t, np.full(41, y0), np.zeros(41), np.full(41, 5.0), np.full(41, 2.0)], 1)
    ref = np.stack([speed * T, 0 * T, 0 * T], 1)
    return ScoringScene(ag, raster, -10.0, -25.0, 0.5, ref, np.array([speed, 0.0]))


def straight(speed=10.0, accel=0.0, lateral=0.0):
    v = np.maximum(speed + accel * T, 0.0)
    x = np.cumsum(v * 0.1)
    y = lateral * (T / 4) ** 3 * (10 - 15 * (T / 4) + 6 * (T / 4) ** 2)
    heading = np.arctan2(np.gradient(y), np.gradient(x))
    return np.stack([x, y, heading], 1)


def test_good_plan_scores_near_one():
    """Keeping the lane at the log's speed on an empty road: PDMS 1."""
    s = score(straight(), road_scene())
    assert s["pdms"][0] == pytest.approx(1.0) and s["nc"][0] == s["dac"][0] == s["ttc"][0] == s["c"][0] == 1.0


def test_collision_gives_nc_zero():
    """Driving into a stopped car ahead is a collision: NC = 0, PDMS = 0."""
    s = score(straight(), road_scene([(20.0, 0.0, 0.0)]))
    assert s["nc"][0] == 0.0 and s["pdms"][0] == 0.0


def test_being_rear_ended_is_not_at_fault():
    """A faster car from behind driving into the ego does not cost NC."""
    s = score(straight(speed=5.0), road_scene([(-12.0, 0.0, 12.0)], speed=5.0))
    assert s["nc"][0] == 1.0


def test_leaving_the_road_gives_dac_zero():
    """A lateral move of 10 m off a 12 m wide road: DAC = 0, PDMS = 0."""
    s = score(straight(lateral=10.0), road_scene())
    assert s["dac"][0] == 0.0 and s["pdms"][0] == 0.0
    assert score(straight(lateral=3.5), road_scene())["dac"][0] == 1.0  # a lane change stays on the road


def test_harsh_brake_fails_comfort():
    """Braking at 8 m/s^2 from 20 m/s exceeds NAVSIM's -4.05 m/s^2: C = 0, but not NC or DAC."""
    s = score(straight(speed=20.0, accel=-8.0), road_scene(speed=20.0))
    assert s["c"][0] == 0.0 and s["nc"][0] == 1.0 and s["dac"][0] == 1.0
    assert score(straight(speed=20.0, accel=-2.0), road_scene(speed=20.0))["c"][0] == 1.0


def test_closing_in_fails_ttc_without_a_collision():
    """Closing to 2 m behind a slower car: no collision within 4 s, but time to collision < 1 s."""
    s = score(straight(speed=10.0), road_scene([(15.0, 0.0, 8.0)]))
    assert s["nc"][0] == 1.0 and s["ttc"][0] == 0.0
    assert s["pdms"][0] == pytest.approx((5 * s["ep"][0] + 2 * s["c"][0]) / 12)


def test_progress_relative_to_the_log():
    """Half the log's distance gives EP about 0.5; beyond it EP stays 1."""
    scene = road_scene(speed=10.0)
    assert score(straight(speed=5.0), scene)["ep"][0] == pytest.approx(0.5, abs=0.02)
    assert score(straight(speed=14.0), scene)["ep"][0] == 1.0


def test_vectorised_over_many_trajectories():
    """Scoring a stack equals scoring one by one."""
    scene = road_scene([(30.0, 0.0, 2.0)])
    trajs = np.stack([straight(), straight(lateral=4.0), straight(accel=-3.0), straight(lateral=12.0)])
    many = score(trajs, scene)
    for i, t in enumerate(trajs):
        one = score(t, scene)
        assert all(one[k][0] == pytest.approx(many[k][i]) for k in many)


def test_box_overlap():
    """Separating axes: overlapping, touching-free and rotated boxes."""
    a = box_corners(np.array(0.0), np.array(0.0), np.array(0.0), 5.0, 2.0)
    b = box_corners(np.array(4.0), np.array(0.5), np.array(0.3), 5.0, 2.0)
    c = box_corners(np.array(0.0), np.array(3.0), np.array(0.0), 5.0, 2.0)
    assert boxes_overlap(a, b) and not boxes_overlap(a, c)


def test_decision_label_avoids_the_blocked_lane():
    """With a stopped car ahead in the lane, the winner-take-all decision moves or brakes."""
    vocab = DecisionVocabulary(ModelConfig.from_name("tiny"))
    scene = road_scene([(25.0, 0.0, 0.0)])
    label, pdms = label_decision(vocab, scene, 10.0)
    traj = vocab.trajectories(10.0)[label]
    assert pdms[label] == pdms.max() > 0
    assert score(traj, scene)["nc"][0] == 1.0


def test_rank_grades_leaving_the_road_by_when():
    """``rank``: a plan that leaves the road late ranks above one that leaves it early (PDMS gives
    both 0), and one that stays on it above both; on the road it is PDMS without the gates."""
    from training.scoring import rank, time_on_road

    scene = road_scene(half_width=3.0)
    stay, late, early = straight(), straight(lateral=4.5), straight(lateral=12.0)
    share = time_on_road(np.stack([stay, late, early]), scene)
    assert share[0] == 1.0 and 0.0 < share[2] < share[1] < 1.0
    r = rank(np.stack([stay, late, early]), scene)
    assert r[0] > r[1] > r[2] > 0.0
    assert score(late, scene)["pdms"][0] == score(early, scene)["pdms"][0] == 0.0
    assert r[0] == pytest.approx(score(stay, scene)["pdms"][0])


def test_rank_counts_a_grazing_pass_as_a_collision():
    """Overtaking a car 2.3 m to the side: no overlap for NC (PDMS keeps it), a collision with the
    margin (rank 0)."""
    from training.scoring import rank

    scene = road_scene([(5.0, 2.3, 5.0)], speed=10.0)
    assert score(straight(), scene)["nc"][0] == 1.0 and rank(straight()[None], scene)[0] == 0.0
