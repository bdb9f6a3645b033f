"""The decision head's path term (``model_core.path_head``)."""

import dataclasses

import numpy as np
import torch

from model_core import PlanOptions, WorldActionModel, build_model
from model_core.path_head import PATH_POINT_STEPS, PathHead, decision_poses, frame_grid, path_points
from tests.conftest import make_scene


def test_the_term_reads_the_frame_where_the_path_goes(test_cfg):
    """A point maps to its place in the bird's-eye frame (x forward to the right, y left up, the
    ego at ``camera_ego_px``): a feature in one cell of the grid raises exactly the paths that
    pass through it, and a point out of sight gets the unseen embedding."""
    cfg = test_cfg
    head = PathHead(cfg)
    ego = torch.tensor([[0.0, 0.0]])
    col, row = cfg.camera_ego_px
    want = torch.tensor([[2 * col / cfg.image_width - 1, 2 * row / cfg.image_height - 1]])
    assert torch.allclose(head.grid(ego), want)
    gh, gw = cfg.grid_hw
    r, c = gh - 1, gw - 1  # a cell away from the ego's: its centre in metres
    cx = ((c + 0.5) * cfg.patch_size - col) / cfg.camera_px_per_m
    cy = (row - (r + 0.5) * cfg.patch_size) / cfg.camera_px_per_m
    frame = torch.zeros(1, gh, gw, cfg.n_context_frames * cfg.d_model)
    frame[0, r, c] = 1.0
    with torch.no_grad():
        head.proj.weight.zero_()
        head.proj.bias.zero_()
        head.proj.weight[0] = 1.0  # the first channel carries the cell's feature
        head.time.zero_()
        head.unseen.zero_()
        head.unseen[1] = 1.0
        head.mlp[0].weight.zero_()
        head.mlp[0].bias.zero_()
        head.mlp[0].weight[0, 0] = 1.0
        head.mlp[0].weight[1, 1] = -1.0
        head.mlp[2].weight.fill_(1.0)
        head.mlp[2].bias.zero_()
    P = len(PATH_POINT_STEPS)
    through = torch.tensor([[cx, cy]]).expand(P, 2)
    beside = through - torch.tensor([2.0 * cfg.patch_size / cfg.camera_px_per_m, 0.0])  # two cells back
    away = torch.full((P, 2), 1e3)  # out of sight
    term = head(frame, torch.stack([through, beside, away])[None])[0]
    assert term[0] > 0.5 * P and abs(term[1]) < 1e-6 and term[2] < 0


def test_a_model_with_a_term_at_zero_serves_the_same_decisions(test_cfg):
    """An added path term starts at zero: the decisions and plans of the model it was added to;
    fitted (any other weights), it moves the decision probabilities and not a forced decision's
    action tokens, and the answers stay batch-invariant."""
    base = build_model(test_cfg, seed=1)
    cfg = dataclasses.replace(test_cfg, decision_path_head=True)
    model = build_model(cfg, seed=1)
    model.load_state_dict({**model.state_dict(), **base.state_dict()})
    model.path_head.reset_output()
    eng, ref = WorldActionModel(model), WorldActionModel(base)
    scenes = [make_scene(cfg, k, speed=6.0 + 3 * k) for k in range(3)]
    opts = PlanOptions(rounds=2, decision="sample", top_d=8, n_samples=2, seed=4)
    for use_cache in (True, False):
        a, b = eng.plan(scenes, opts, use_cache=use_cache), ref.plan(scenes, opts, use_cache=use_cache)
        for x, y in zip(a, b, strict=True):
            assert x.decision_topk == y.decision_topk
            assert np.array_equal(x.samples[1].action_tokens, y.samples[1].action_tokens)
    with torch.no_grad():
        for p in model.path_head.mlp.parameters():
            p.normal_(0, 0.5)
    forced = PlanOptions(rounds=2, decision=77, seed=5)
    a, b = eng.plan(scenes, forced), ref.plan(scenes, forced)
    assert [k for k, _ in a[0].decision_topk] != [k for k, _ in b[0].decision_topk]
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.samples[0].action_tokens, y.samples[0].action_tokens)
    (alone,) = eng.plan(scenes[2:], forced)
    assert [k for k, _ in alone.decision_topk] == [k for k, _ in a[2].decision_topk]
    assert np.allclose([p for _, p in alone.decision_topk], [p for _, p in a[2].decision_topk], rtol=1e-5)


def test_path_points_and_the_frame_grid(test_cfg, engine):
    """Every decision's path at each row's speed, at 0.5 s steps; the frame grid holds each
    cell's token embeddings of the context frames side by side, oldest first."""
    pts = path_points(decision_poses(engine.decisions, [0.0, 10.0]))
    assert pts.shape == (2, test_cfg.n_decisions, len(PATH_POINT_STEPS), 2)
    for k, v in enumerate([0.0, 10.0]):
        want = engine.decisions.trajectories(v)[:, [int(round(t / test_cfg.action_dt)) - 1 for t in (0.5, 4.0)], :2]
        assert np.allclose(pts[k][:, [0, -1]].numpy(), want, atol=1e-5)
    gh, gw = test_cfg.grid_hw
    F, n = test_cfg.n_context_frames, test_cfg.tokens_per_frame
    x = torch.arange(100 + F * n, dtype=torch.float)[None, :, None].expand(1, -1, 2)  # d = 2: a position's index twice
    g = frame_grid(test_cfg, x, 100)
    assert g.shape == (1, gh, gw, F * 2)
    assert g[0, 0, 0].tolist() == [100, 100, 100 + n, 100 + n, 100 + 2 * n, 100 + 2 * n]
    assert g[0, 0, 1, 0] == 101 and g[0, 1, 0, 0] == 100 + gw
