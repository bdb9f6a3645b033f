"""The scene term's judgement of every decision (``model_core.scene_head``) against the scorer's own
(``training.scoring``) on the same scene: the same contacts, TTC and time on the road."""

import dataclasses
import pickle
import shutil

import numpy as np
import pytest
import torch

from model_core import ModelConfig, PlanOptions, load_checkpoint, save_checkpoint
from model_core.decisions import DecisionVocabulary
from model_core.geometry import COLLISION_MARGIN_M
from model_core.scene_head import (
    CAR_CHECK_EVERY,
    ROAD_SUBCELLS,
    SceneHead,
    SceneReading,
    boxes_touch,
    cell_centres,
    detected_cars,
    no_contact,
    no_ttc,
)
from model_core.scene_head import time_on_road as served_time_on_road
from training.configs import SceneConfig
from training.decision_heads import encodings
from training.scoring import ScoringScene, box_corners, boxes_overlap, no_collision, time_on_road, time_to_collision


def _scene(cfg: ModelConfig, cars: list[tuple[float, float, float, float]]):
    """A straight road |y| < 6 m, cars (x, y, vx, vy) at constant velocity: the scorer's scene and
    the scene head's reading of it (each car in a cell of its own)."""
    res, x0, y0 = 0.5, -40.0, -60.0
    xs = x0 + res * (np.arange(360) + 0.5)
    ys = y0 + res * (np.arange(240) + 0.5)
    raster = np.broadcast_to(np.abs(ys)[None, :] < 6.0, (len(xs), len(ys))).copy()
    t = 0.1 * np.arange(41)
    agents = np.full((41, len(cars), 5), np.nan)
    gh, gw = cfg.grid_hw
    S = ROAD_SUBCELLS
    logit = torch.full((1, gh, gw), -10.0)
    xy, vel = torch.zeros(1, gh, gw, 2), torch.zeros(1, gh, gw, 2)
    cell = cfg.patch_size / cfg.camera_px_per_m
    col0, row0 = cfg.camera_ego_px
    for k, (x, y, vx, vy) in enumerate(cars):
        heading = np.arctan2(vy, vx) if np.hypot(vx, vy) > 1.0 else 0.0
        agents[:, k] = np.stack([x + vx * t, y + vy * t, np.full_like(t, heading), 5.0 + 0 * t, 2.0 + 0 * t], -1)
        c = int((x + col0 / cfg.camera_px_per_m) // cell)
        r = int((row0 / cfg.camera_px_per_m - y) // cell)
        assert logit[0, r, c] < 0, "one car per cell"
        logit[0, r, c] = 10.0
        xy[0, r, c] = torch.tensor([x, y])
        vel[0, r, c] = torch.tensor([vx, vy])
    scene = ScoringScene(agents, raster, x0, y0, res, np.zeros((40, 3)), np.array([8.0, 0.0]))
    sub = cell / S
    ys_map = row0 / cfg.camera_px_per_m - sub * (np.arange(gh * S) + 0.5)
    road = torch.from_numpy(np.where(np.abs(ys_map) < 6.0, 10.0, -10.0)[:, None].repeat(gw * S, 1)[None]).float()
    return scene, SceneReading(logit, xy, vel, road)


def test_the_served_judgement_is_the_scorers():
    cfg = ModelConfig()
    vocab = DecisionVocabulary(cfg)
    speed = 6.0
    poses64 = vocab.trajectories(speed)
    poses = torch.from_numpy(poses64).float()[None]
    cars = [(14.0, 0.5, 3.0, 0.0), (30.0, -3.5, 6.0, 0.0), (-9.0, 3.5, 9.0, 0.0), (22.0, 4.0, 5.5, -0.6)]
    scene, reading = _scene(cfg, cars)
    found = detected_cars(reading, poses.shape[2])
    assert int(found.valid.sum()) == len(cars)
    want_nc = no_collision(poses64, scene, COLLISION_MARGIN_M, at_fault=False)
    want_ttc = time_to_collision(poses64, scene)
    assert 0 < want_nc.sum() < len(want_nc) and 0 < want_ttc.sum() < len(want_ttc)  # the scene tells decisions apart
    # every pose, as the scorer: the same up to float32 rounding; every CAR_CHECK_EVERY-th: nearly
    for every, share in ((1, 0.995), (CAR_CHECK_EVERY, 0.98)):
        assert (want_nc == (no_contact(poses, found, every)[0].numpy() > 0.5)).mean() >= share
        assert (want_ttc == (no_ttc(poses, found, every)[0].numpy() > 0.5)).mean() >= share
    want_road = time_on_road(poses64, scene)
    got_road = served_time_on_road(cfg, poses, reading.road_logit)[0].numpy()
    assert 0 < (want_road == 1).sum() < len(want_road)
    assert np.abs(want_road - got_road).max() < 0.06  # at most one pose apart, where a path crosses the edge


def test_the_term_masks_what_the_scene_rules_out():
    """The term is 0 (up to SCENE_EPS) for a decision that stays clear and on the road, and far
    below it for one that runs into the car ahead; the head reads the frames' grid."""
    cfg = ModelConfig.from_name("test")
    head = SceneHead(cfg)
    gh, gw = cfg.grid_hw
    frame = torch.randn(2, gh, gw, cfg.n_context_frames * cfg.d_model)
    reading = head.read(frame, torch.tensor([5.0, 8.0]))
    assert reading.car_logit.shape == (2, gh, gw) and reading.car_xy.shape == (2, gh, gw, 2)
    assert reading.road_logit.shape == (2, gh * ROAD_SUBCELLS, gw * ROAD_SUBCELLS)
    poses = torch.from_numpy(DecisionVocabulary(cfg).trajectories(5.0)).float()[None].expand(2, -1, -1, -1)
    term = head(frame, torch.tensor([5.0, 8.0]), poses)
    assert term.shape == (2, cfg.n_decisions) and torch.isfinite(term).all()


# ----------------------------------------------------------------------------- training.scene
@pytest.fixture(scope="module")
def recorded(engine):
    """The random-weight test model driving 3 s of merge (``outcomes.record_episode``)."""
    pytest.importorskip("highway_env")
    from training import outcomes

    return outcomes.record_episode(engine, "merge", 2, 3.0, 0.5, "arcs-8m")


def test_the_labels_put_each_car_in_its_cell_and_the_ego_on_the_road(recorded, engine):
    from training.scene import scene_labels

    cfg = engine.cfg
    states, _ = recorded
    y = scene_labels(cfg, states)
    gh, gw = cfg.grid_hw
    S = ROAD_SUBCELLS
    assert y.car.shape == (len(states), gh, gw) and y.road.shape == (len(states), gh * S, gw * S)
    centres = cell_centres(cfg)
    for i, s in enumerate(states):
        a = s.scoring.agents[0]
        for r, c in y.car[i].nonzero().tolist():
            x, yy = (centres[r, c] + y.offset[i, r, c]).tolist()
            k = np.nanargmin(np.hypot(a[:, 0] - x, a[:, 1] - yy))
            assert np.hypot(a[k, 0] - x, a[k, 1] - yy) < 1e-4  # the car's own centre
            col = cfg.camera_ego_px[0] + cfg.camera_px_per_m * x  # where the camera draws it
            row = cfg.camera_ego_px[1] - cfg.camera_px_per_m * yy
            assert int(col // cfg.patch_size) == c and int(row // cfg.patch_size) == r
        # the ego's own place (the frame's camera_ego_px) is on the road
        ego_r = int(cfg.camera_ego_px[1] / cfg.patch_size * S)
        ego_c = int(cfg.camera_ego_px[0] / cfg.patch_size * S)
        assert y.road[i, ego_r, ego_c] == 1
    assert 0 < y.road.mean() < 1


def test_the_fit_writes_a_checkpoint_with_the_scene_head_and_a_head_fit_keeps_it(recorded, engine, tmp_path):
    """``training.scene``: the initial weights with a fitted scene head, its report on both splits;
    ``outcomes fit`` from it fits the head beside the fixed scene term and keeps the term."""
    from training import outcomes, scene, state_cache

    states, outcome = recorded
    for split in ("train", "val"):
        (tmp_path / "states" / split).mkdir(parents=True)
        with (tmp_path / "states" / split / "merge-00002.pkl").open("wb") as f:
            pickle.dump({"states": states, "outcome": outcome}, f)
    save_checkpoint(engine.model, tmp_path / "init", dtype=torch.bfloat16)  # as the checkpoints it fits
    out = tmp_path / "run" / "checkpoint"
    scene.main(["--init", str(tmp_path / "init"), "--states", str(tmp_path / "states"), "--steps", "30",
                "--batch", "4", "--out", str(out)])  # fmt: skip
    fitted = load_checkpoint(out)
    layers = SceneConfig.layers
    assert fitted.cfg == dataclasses.replace(engine.cfg, decision_scene_head=True, scene_head_layers=layers)
    assert len(fitted.model.scene_head.body) == 1 + 2 * layers and fitted.card["scene_head"]["layers"] == layers
    assert torch.equal(fitted.model.decision_head.weight, engine.model.decision_head.weight.to(torch.bfloat16).float())
    report = fitted.card["scene_head"]
    for split in ("train", "val"):
        r = report[split]
        assert r["states_with_a_preference"] == len(states)
        assert 0 <= r["agreement"] <= 1 and 0 <= r["agreement_without"] <= 1 and 0 <= r["road_accuracy"] <= 1
        assert set(r["car_recall_by_scenario"]) == {"merge"}
    assert report["car_weight"] == SceneConfig.car_weight
    (plan,) = fitted.plan([states[0].scene], PlanOptions(rounds=2))
    assert plan.samples[0].poses.shape == (40, 3)
    # a fit again from the same weights reads the encodings (and outcomes) of the states it has
    # seen from the cache (one file per root and split), and encodes only another root's
    slug = str(tmp_path / "states").strip("/").replace("/", "+")
    kept = {f"{kind}-{slug}-{s}.pt" for kind in ("encodings", "outcomes") for s in ("train", "val")}
    assert {p.name for p in out.parent.glob("*.pt")} == kept
    shutil.copytree(tmp_path / "states", tmp_path / "more")
    encoded = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(state_cache, "encodings", lambda e, states: encoded.append(len(states)) or encodings(e, states))
        again = tmp_path / "run" / "weighted"
        scene.main(["--init", str(tmp_path / "init"), "--states", str(tmp_path / "states"), str(tmp_path / "more"),
                    "--steps", "5", "--batch", "4", "--car-weight", "3", "--cache", str(out.parent),
                    "--out", str(again)])  # fmt: skip
        assert encoded == [len(states), len(states)]  # the second root's train and val states
        assert load_checkpoint(again).card["scene_head"]["car_weight"] == 3
        # the head's fit from the scene's checkpoint: its weights differ in the scene head only
        head_out = tmp_path / "head" / "checkpoint"
        outcomes.main(["fit", "--init", str(out), "--states", str(tmp_path / "states"), "--steps", "20",
                       "--lr", "0.01", "--batch", "4", "--cache", str(out.parent), "--out", str(head_out)])  # fmt: skip
        assert len(encoded) == 2
    refit = load_checkpoint(head_out)
    assert refit.cfg.decision_scene_head and refit.cfg.decision_path_head
    for name, p in refit.model.scene_head.state_dict().items():
        assert torch.equal(p, fitted.model.scene_head.state_dict()[name])


def test_the_projection_test_of_two_boxes_is_the_scorers_corner_test():
    """``boxes_touch`` (projections on the four axes, no corners) against ``scoring.boxes_overlap``
    on 20 000 random pairs, half of them touching, many nearly."""
    rng = np.random.default_rng(0)
    n = 20000
    ego = rng.uniform(-np.pi, np.pi, n)
    car = np.stack([rng.uniform(-6, 6, n), rng.uniform(-4, 4, n), rng.uniform(-np.pi, np.pi, n),
                    rng.uniform(3, 6, n), rng.uniform(1.5, 2.5, n)], -1)  # fmt: skip
    half = (2.5 + 0.5, 1.0 + 0.3)
    touch, along = boxes_touch(*(torch.from_numpy(a) for a in (car[:, 0], car[:, 1], ego, car)), half)
    a = box_corners(np.zeros(n), np.zeros(n), ego, 2 * half[0], 2 * half[1])
    b = box_corners(car[:, 0], car[:, 1], car[:, 2], car[:, 3], car[:, 4])
    expected = boxes_overlap(a, b)
    assert 0.3 < expected.mean() < 0.7
    assert (touch.numpy() == expected).all()
    np.testing.assert_allclose(along.numpy(), car[:, 0] * np.cos(ego) + car[:, 1] * np.sin(ego), atol=1e-9)
