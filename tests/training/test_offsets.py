"""Lane-offset logs: the car carried off its lane's centre and direction, the expert's way back."""

import json
from pathlib import Path

import numpy as np
import pytest

from training.log_format import Episode, scene_at

pytest.importorskip("highway_env")

from training import offsets, probes  # noqa: E402
from training.sim import env as sim_env  # noqa: E402
from training.sim import expert as sim_expert  # noqa: E402
from training.sim import forks as sim_forks  # noqa: E402
from training.sim import record as sim_record  # noqa: E402


def _lane_coordinates(u, row):
    """(lateral m left positive, heading off the lane rad left positive) of a logged pose."""
    from highway_env.vehicle.kinematics import Vehicle

    probe = Vehicle(u.road, row[:2], heading=row[2])
    lane = u.road.network.get_lane(u.road.network.get_closest_lane_index(row[:2], row[2]))
    s, lat = lane.local_coordinates(probe.position)
    return -lat, -float((row[2] - lane.heading_at(s) + np.pi) % (2 * np.pi) - np.pi)


def test_an_offset_log_ends_its_carried_second_where_asked_and_the_expert_comes_back():
    """Carried 1 s along a line, the car is 1.2 m left of its lane's centre and turned 0.03 rad
    left at the scene's step, moving straight ahead (no sideways motion, no yaw rate); the scene
    cut there has the keep-lane expert's way back as its label (within 0.4 m of the centre and
    0.02 rad of its direction at 4 s); the simulator copied from is left as it was."""
    env, _ = sim_env.make_env("highway-sparse")
    env.reset(seed=4)
    u = env.unwrapped
    expert = sim_expert.install_expert(env)
    for _ in range(20):
        env.step(np.zeros(2, dtype=np.float32))
    t, position = u.time, u.vehicle.position.copy()
    log = sim_forks.offset_log(env, list(expert.route or []), 22.0, 1.2, 0.03)
    assert u.time == t and np.array_equal(u.vehicle.position, position)
    assert len(log["ego"]) == 51 and list(log["frame_steps"]) == list(range(0, 51, 5))
    assert log["perturbed"][:10].all() and not log["perturbed"][10:].any() and log["frames"].std() > 5
    lateral, heading = _lane_coordinates(u, log["ego"][10])
    assert abs(lateral - 1.2) < 0.02 and abs(heading - 0.03) < 1e-3
    ep = Episode(Path("highway-sparse-00004"), sim_record.log_meta("highway-sparse", 4), **log)
    assert [f for f in range(len(ep.frame_steps)) if scene_at(ep, f) is not None] == [2]
    rec = scene_at(ep, 2)
    assert abs(rec.velocity[1]) < 0.05 and abs(rec.yaw_rate) < 1e-3
    lateral, heading = _lane_coordinates(u, log["ego"][50])
    assert abs(lateral) < 0.4 and abs(heading) < 0.02
    env.close()


def test_offset_episodes_are_written_once_and_drawn_per_seed(tmp_path):
    """An episode's logs: one per copy (2-3 s: at 2.0 and 2.5 s), named by step, with what was drawn
    in their meta (the same on every run of that seed); done episodes are skipped."""
    args = ("merge", 2, str(tmp_path), 3.0, 0.5, 1.5, 0.05)
    scenario, seed, n = offsets._job(args)
    assert n == 2 and offsets._job(args)[2] == -1
    files = sorted((tmp_path / "train").glob("merge-00002-*.npz"))
    assert [f.stem[-4:] for f in files] == ["0020", "0025"]
    meta = json.loads(str(np.load(files[1])["meta"]))
    assert (meta["offset"]["lateral"], meta["offset"]["heading"]) == offsets.draw(2, 25, 1.5, 0.05)
    assert json.loads(offsets.episode_done_path(tmp_path, "merge", 2).read_text()) == {"logs": 2}


def test_lane_response_reads_the_experts_way_back(engine):
    """``probes.lane_response``: per case, the label is the expert's way back (to the right from
    left of the lane's centre, and the other way), and the model's plans are measured against it."""
    r = probes.lane_response(engine, [2], scenarios=("highway-sparse",), cases=((1.0, 0.0), (-1.0, 0.0)))
    assert r["states"] == 2 and np.isfinite([r["slope_y2"], r["error_y2_m"]]).all()
    left, right = r["by_case"]["+1.0 m +0.00 rad"], r["by_case"]["-1.0 m +0.00 rad"]
    assert -1.1 < left["label_y2"] < -0.7 and 0.7 < right["label_y2"] < 1.1
