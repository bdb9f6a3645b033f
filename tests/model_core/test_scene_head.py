"""The decision head's scene term in a model (``model_core.scene_head``): served with the head's
logits, neutral when the scene rules nothing out, batch-invariant. Its judgement against the
scorer's: ``tests/training/test_scene_head.py``."""

import dataclasses

import numpy as np
import pytest
import torch

from model_core import PlanOptions, WorldActionModel, build_model
from tests.conftest import make_scene


def _neutral(head) -> None:
    """No car anywhere, road everywhere: every decision's G is 1."""
    with torch.no_grad():
        head.out.weight.zero_()
        head.out.bias.zero_()
        head.out.bias[0] = -10.0
        head.out.bias[5:] = 10.0


@pytest.fixture(scope="module")
def models(test_cfg):
    base = build_model(test_cfg, seed=1)
    cfg = dataclasses.replace(test_cfg, decision_scene_head=True)
    model = build_model(cfg, seed=1)
    model.load_state_dict({**model.state_dict(), **base.state_dict()})
    return cfg, model, base


def test_a_neutral_scene_serves_the_models_decisions(models):
    cfg, model, base = models
    _neutral(model.scene_head)
    eng, ref = WorldActionModel(model), WorldActionModel(base)
    scenes = [make_scene(cfg, k, speed=6.0 + 3 * k) for k in range(3)]
    opts = PlanOptions(rounds=2, decision="sample", top_d=8, n_samples=2, seed=4)
    for use_cache in (True, False):
        a, b = eng.plan(scenes, opts, use_cache=use_cache), ref.plan(scenes, opts, use_cache=use_cache)
        for x, y in zip(a, b, strict=True):
            assert [k for k, _ in x.decision_topk] == [k for k, _ in y.decision_topk]
            assert np.allclose([p for _, p in x.decision_topk], [p for _, p in y.decision_topk], rtol=1e-4)
            assert np.array_equal(x.samples[1].action_tokens, y.samples[1].action_tokens)


def test_a_scene_off_the_road_moves_the_decisions_and_not_the_actions(models, monkeypatch):
    """What the head reads replaced by a straight road 8 m wide around the ego and no car: the
    served decisions keep to it; a forced decision's action tokens stay; answers are
    batch-invariant."""
    cfg, model, base = models
    head = model.scene_head
    read = head.read

    def narrow_road(frame, speed):
        r = read(frame, speed)
        r.car_logit = torch.full_like(r.car_logit, -10.0)
        rows = r.road_logit.shape[1]
        y = (cfg.camera_ego_px[1] - (torch.arange(rows) + 0.5) * cfg.image_height / rows) / cfg.camera_px_per_m
        r.road_logit = torch.where(y.abs() < 3.0, 10.0, -10.0)[None, :, None].expand_as(r.road_logit).clone()
        return r

    monkeypatch.setattr(head, "read", narrow_road)
    eng, ref = WorldActionModel(model), WorldActionModel(base)
    scenes = [make_scene(cfg, k, speed=4.0 + 2 * k) for k in range(3)]
    a, b = eng.plan(scenes, PlanOptions(rounds=2, seed=5)), ref.plan(scenes, PlanOptions(rounds=2, seed=5))
    assert any([k for k, _ in x.decision_topk] != [k for k, _ in y.decision_topk] for x, y in zip(a, b, strict=True))
    for x, scene in zip(a, scenes, strict=True):  # the road's edge 4 m out, the car's side 1.5 m
        assert np.abs(eng.decisions.trajectories(scene.velocity[0])[x.decision_topk[0][0], :, 1]).max() < 2.6
    forced = PlanOptions(rounds=2, decision=77, seed=5)
    a, b = eng.plan(scenes, forced), ref.plan(scenes, forced)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.samples[0].action_tokens, y.samples[0].action_tokens)
    (alone,) = eng.plan(scenes[2:], forced)
    assert [k for k, _ in alone.decision_topk] == [k for k, _ in a[2].decision_topk]
    assert np.allclose([p for _, p in alone.decision_topk], [p for _, p in a[2].decision_topk], rtol=1e-5)


def test_surprise_gives_each_counterfactual_the_scene_check_and_a_calibrated_risk(models, monkeypatch):
    """What the head reads replaced by a road 8 m wide and one car 12 m ahead at the ego's speed:
    a counterfactual 6 m to the side leaves the road, one that keeps to the lane does not, a hard
    acceleration runs into the car; each check is ``judge``'s of the trajectory the engine
    conditions on. Risk needs the weights and rises with what they weigh; a model without the
    head gives neither."""
    from model_core import Actions, EditOptions, LateralShift
    from model_core.config import RISK_FEATURES
    from model_core.scene_head import cell_centres

    cfg, model, base = models
    head = model.scene_head
    read = head.read

    def scene(frame, speed):
        r = read(frame, speed)
        rows = r.road_logit.shape[1]
        y = (cfg.camera_ego_px[1] - (torch.arange(rows) + 0.5) * cfg.image_height / rows) / cfg.camera_px_per_m
        r.road_logit = torch.where(y.abs() < 4.0, 10.0, -10.0)[None, :, None].expand_as(r.road_logit).clone()
        c = cell_centres(cfg)
        near = ((c - torch.tensor([12.0, 0.0])).norm(dim=-1)).argmin()
        r.car_logit = torch.full_like(r.car_logit, -10.0)
        r.car_logit.view(r.car_logit.shape[0], -1)[:, near] = 10.0
        r.car_xy = c.expand_as(r.car_xy).clone()
        r.car_xy.view(r.car_xy.shape[0], -1, 2)[:, near] = torch.tensor([12.0, 0.0])
        r.car_velocity = torch.zeros_like(r.car_velocity)
        r.car_velocity[..., 0] = speed[:, None, None]
        return r

    monkeypatch.setattr(head, "read", scene)
    s = make_scene(cfg, 3, speed=8.0)
    t = np.arange(1, 41) * 0.1
    fact = Actions(trajectory=np.stack([8.0 * t, 0 * t], 1))
    cfs = [LateralShift(0.0), LateralShift(6.0), Actions(accelerations=np.tile([3.0, 0.0], (40, 1)))]
    (r,) = WorldActionModel(model).surprise([s], [fact], [cfs], EditOptions(seed=2))
    assert r.risk is None and set(r.scene) == {"no_contact", "time_on_road", "no_ttc", "road_margin"}
    assert r.distance_m[0] < 0.05 and 3.0 < r.distance_m[1] < 6.0  # the shift builds up over the 4 s
    assert r.scene["time_on_road"][0] == 1.0 and r.scene["road_margin"][0] > 0 and r.scene["no_contact"][0] == 1.0
    assert r.scene["time_on_road"][1] < 0.5 and r.scene["road_margin"][1] < 0
    assert r.scene["no_contact"][2] == 0.0 and r.scene["no_ttc"][2] == 0.0
    weights = [0.0] * (len(RISK_FEATURES) + 1)
    weights[RISK_FEATURES.index("contact")] = weights[RISK_FEATURES.index("off_road")] = 6.0
    weights[-1] = -3.0
    calibrated = dataclasses.replace(cfg, risk_weights=tuple(weights))
    monkeypatch.setattr(model, "cfg", calibrated)
    eng = WorldActionModel(model)
    (c,) = eng.surprise([s], [fact], [cfs], EditOptions(seed=2))
    assert np.array_equal(c.overall, r.overall) and c.risk.shape == (3,)
    off_road = 1 - np.sqrt(r.scene["time_on_road"][1])
    assert c.risk[0] == pytest.approx(1 / (1 + np.exp(3.0))) and c.risk[2] > 0.9
    assert c.risk[1] == pytest.approx(1 / (1 + np.exp(3.0 - 6.0 * off_road)), rel=1e-5)
    (batched, _) = eng.surprise([s, make_scene(cfg, 4)], [fact, None], [cfs, cfs[:1]], EditOptions(seed=2))
    assert np.allclose(batched.risk, c.risk, atol=1e-6)
    (plain,) = WorldActionModel(base).surprise([s], [fact], [cfs], EditOptions(seed=2))
    assert plain.scene is None and plain.risk is None
    with pytest.raises(ValueError, match="risk_weights"):
        dataclasses.replace(cfg, risk_weights=(1.0, 2.0))
