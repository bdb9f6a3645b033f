"""The cars in a frame, matched one to one, and the AUROC a safety service would read: on drawn
frames with known answers, and on a real highway-env render against the simulator's own cars."""

import numpy as np
import pytest

from model_core import ModelConfig
from training.world_metrics import auroc, find_cars, find_ego, frame_metrics, match_cars, to_ego_m

CFG = ModelConfig.from_name("tiny")  # 4 px/m, the ego at (64, 64) of a 256 x 128 frame
CAR, EGO = (100, 200, 255), (50, 200, 0)


def draw(cars_m, ego: bool = True) -> np.ndarray:
    """A grey road with a 5 x 2 m car (20 x 8 px) at each ego-frame position, and the ego."""
    f = np.full((CFG.image_height, CFG.image_width, 3), 100, np.uint8)
    col0, row0 = CFG.camera_ego_px
    for (x, y), colour in [*((c, CAR) for c in cars_m), *([((0.0, 0.0), EGO)] if ego else [])]:
        c, r = round(col0 + 4 * x), round(row0 - 4 * y)
        f[r - 4 : r + 4, c - 10 : c + 10] = colour
    return f


def test_cars_and_the_ego_are_found_where_they_were_drawn():
    """Centres within a pixel (0.25 m) of where each car was drawn, in the ego frame (x forward,
    y left); specks below the size floor are not cars; no ego drawn: none found."""
    cars = [(20.0, 0.0), (-8.0, 4.0), (35.0, -3.5)]
    frame = draw(cars)
    frame[5:8, 5:8] = CAR  # a 9 px speck
    found = find_cars(frame, CFG)
    assert len(found) == 3
    for c in cars:
        assert np.min(np.linalg.norm(found - np.array(c), axis=1)) < 0.25
    assert np.hypot(*find_ego(frame, CFG)) < 0.25 and find_ego(draw(cars, ego=False), CFG) is None
    assert np.allclose(to_ego_m(np.array([[64.0 + 8, 64.0 - 4]]), CFG), [[2.0, 1.0]])


def test_matching_is_one_to_one_within_the_radius():
    """Two imagined cars near one real car match it once; a car 5 m off is not a match; the
    pooled recall, precision and centre error follow."""
    real = np.array([[10.0, 0.0], [30.0, 3.5]])
    imagined = np.array([[10.5, 0.0], [10.0, 2.5], [35.0, 3.5]])
    assert np.allclose(sorted(match_cars(real, imagined)), [0.5])
    assert len(match_cars(real, np.zeros((0, 2)))) == 0
    m = frame_metrics([(draw(real), draw(imagined, ego=False)), (draw(real), draw(real))], CFG)
    assert m["real_cars"] == 4 and m["recall"] == pytest.approx(3 / 4) and m["precision"] == pytest.approx(3 / 5)
    assert m["centre_error_m"] == pytest.approx(0.5 / 3, abs=0.1) and m["ego_missing"] == 0.5


def test_auroc_counts_the_pairs_ranked_right():
    assert auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == 0.75
    assert auroc([1.0, 1.0], [1, 0]) == 0.5 and auroc([0.2, 0.1], [1, 0]) == 1.0
    assert auroc([0.1, 0.2], [0, 0]) is None


def test_the_cars_of_a_real_render_are_found_where_the_simulator_has_them():
    """highway-env's own frame through the project's camera: every other car whose whole body lies
    in the frame is found within 0.5 m of where the simulator puts it, and nothing else is."""
    pytest.importorskip("highway_env")
    from training.log_format import to_ego
    from training.sim.env import ego_frame_image, make_env

    env, _ = make_env("highway-dense")
    env.reset(seed=3)
    for _ in range(5):
        env.step(np.zeros(2, np.float32))
    u = env.unwrapped
    ego = u.vehicle
    frame = ego_frame_image(env.render(), ego.heading)
    others = np.array([v.position for v in u.road.vehicles if v is not ego])
    env.close()
    expected = to_ego(others, ego.position, ego.heading)
    half_w, half_h = CFG.image_width / 8, CFG.image_height / 8  # metres from the frame's centre
    col0, row0 = CFG.camera_ego_px
    cx, cy = (CFG.image_width / 2 - col0) / 4, (row0 - CFG.image_height / 2) / 4
    inside = (np.abs(expected[:, 0] - cx) < half_w - 3.0) & (np.abs(expected[:, 1] - cy) < half_h - 1.5)
    found = find_cars(frame, CFG)
    assert inside.sum() >= 2, "the scene should hold cars in view"
    errors = match_cars(expected[inside], found, radius=0.5)
    assert len(errors) == inside.sum(), (expected[inside], found)
    near_edge = ~inside & (np.abs(expected[:, 0] - cx) < half_w + 3.0) & (np.abs(expected[:, 1] - cy) < half_h + 1.5)
    assert len(found) <= inside.sum() + near_edge.sum()
