import numpy as np
import pytest
import torch

from model_core import ActionTokenizer, ModelConfig

T = np.arange(1, 41) * 0.1
V0 = np.array([10.0, 0.0])


def _blend(s):
    return s**3 * (10 - 15 * s + 6 * s * s)


TRAJECTORIES = {
    "straight": np.stack([10 * T, 0 * T], 1),
    "curve": np.stack([50 * np.sin(10 * T / 50), 50 * (1 - np.cos(10 * T / 50))], 1),
    "lane_change": np.stack([10 * T, 3.5 * _blend(T / 4)], 1),
    "braking": np.stack([10 * T - 0.5 * 2.0 * T**2, 0 * T], 1),
    "stopping": np.stack([10 * np.minimum(T, 10 / 3) - 1.5 * np.minimum(T, 10 / 3) ** 2, 0 * T], 1),
}


@pytest.fixture(scope="module")
def tok():
    return ActionTokenizer(ModelConfig.from_name("tiny"))


def _round_trip(tok, poses, v0):
    ids, w = tok.encode(poses, v0)
    dense = torch.zeros(40, tok.vocab, dtype=torch.float64).scatter_add_(-1, ids, w)
    return tok.decode(dense[None], torch.tensor(v0)[None])["poses"][0].numpy()


@pytest.mark.parametrize("name", sorted(TRAJECTORIES))
def test_round_trip_within_a_millimetre(tok, name):
    """trajectory -> soft labels -> expectation -> poses reproduces the input within 1 mm over 4 s."""
    poses = TRAJECTORIES[name]
    out = _round_trip(tok, poses, V0)
    assert np.abs(out[:, :2] - poses).max() < 1e-3


def _slip_jump():
    """highway-env's bicycle when its steering jumps: the direction of travel turns 0.1 rad at
    once (0.2 m sideways in the first 0.1 s at 20 m/s) and the car goes on that way. The exact
    inverse needs 20 m/s^2 sideways in the first step; clipped to the grid, the path would end
    6 m to the right of the poses."""
    v1 = 20.0 * np.array([np.cos(0.1), np.sin(0.1)])
    exact = np.zeros((40, 2))
    exact[0] = (v1 - [20.0, 0.0]) / 0.1  # the heading of v0 is 0: the instantaneous frame is the ego's
    return np.array([20.0, 0.0]), T[:, None] * v1, exact


def _tight_curve():
    """A 14 m curve at 8 m/s: 4.6 m/s^2 sideways at every step, 4 m/s^2 once clipped."""
    r, v = 14.0, 8.0
    exact = np.tile([0.0, v * v / r], (40, 1))
    return np.array([v, 0.0]), np.stack([r * np.sin(v * T / r), r * (1 - np.cos(v * T / r))], 1), exact


@pytest.mark.parametrize("case", [_slip_jump, _tight_curve])
def test_beyond_the_grid_the_nearest_path_within_it(tok, case):
    """Where the exact accelerations leave the grid, the encoding takes the accelerations within it
    whose integrated path comes nearest the poses, not the exact ones clipped: it misses them by at
    most half as much on average and ends within 0.3 of the clipped path's miss (the slip jump: 0.07
    m against 3.3 on average, 0 against 6.4 at 4 s; the curve, which no path within the grid can
    follow: 0.6 against 1.3, 1.1 against 4.1), and the soft labels decode to it."""
    v0, poses, exact = case()
    acc = tok.trajectory_to_accelerations(poses, v0)
    assert np.abs(acc).max() <= tok.accel_max + 1e-9
    v = torch.tensor(v0)[None]
    fitted = tok.integrate(torch.from_numpy(acc)[None], v)[0].numpy()[:, :2]
    clipped = tok.integrate(torch.from_numpy(np.clip(exact, -tok.accel_max, tok.accel_max))[None], v)[0].numpy()
    miss = np.linalg.norm(clipped[-1, :2] - poses[-1])
    assert miss > 2.0 and np.linalg.norm(fitted[-1] - poses[-1]) < 0.3 * miss
    assert np.linalg.norm(fitted - poses, axis=1).mean() < 0.5 * np.linalg.norm(clipped[:, :2] - poses, axis=1).mean()
    assert np.abs(_round_trip(tok, poses, v0)[:, :2] - fitted).max() < 1e-3  # the labels decode to the fit


def test_navsim_eight_poses_round_trip(tok):
    """NAVSIM's 8 poses at 0.5 s are accepted, and decoding gives them back at 0.5 s."""
    poses = TRAJECTORIES["curve"][4::5]
    out = tok.navsim_poses(torch.from_numpy(_round_trip(tok, poses, V0)))
    assert out.shape == (8, 3)
    assert np.abs(out[:, :2].numpy() - poses).max() < 1e-3


def test_heading_follows_the_path(tok):
    """Decoded headings are the direction of travel (curve of radius 50 m at 10 m/s)."""
    out = _round_trip(tok, TRAJECTORIES["curve"], V0)
    assert abs(out[-1, 2] - 10 * 4.0 / 50) < 0.02


def test_soft_labels_have_four_weights_summing_to_one(tok):
    """Labels sum to 1 with at most 4 non-zero weights, and reproduce the acceleration exactly."""
    acc = torch.tensor([[0.123, -3.3], [4.0, -4.0], [-1.0, 2.5], [9.0, 0.0]])
    dense = tok.dense_labels(acc)
    assert torch.allclose(dense.sum(-1), torch.ones(4, dtype=torch.float64))
    assert int((dense > 0).sum(-1).max()) <= 4
    back = tok.expectation(dense)
    assert torch.allclose(back[:3], acc[:3].double(), atol=1e-9)
    assert torch.allclose(back[3], torch.tensor([4.0, 0.0], dtype=torch.float64))  # clipped to the grid


def test_mode_aware_picks_one_mode_of_a_bimodal_distribution(tok):
    """A bimodal distribution decodes to one mode under mode-aware decoding, not to the average."""
    X = tok.prototypes

    def bump(m):
        g = torch.exp(-((X - torch.tensor(m)) ** 2).sum(-1) / (2 * 0.3**2))
        return g / g.sum()

    q = 0.55 * bump([-2.0, 0.0]) + 0.45 * bump([2.0, 0.0])
    mean = tok.expectation(q)
    mode = tok.mode_aware(q[None])[0]
    assert abs(mean[0].item() - (-0.2)) < 0.05  # the average lies between the modes
    assert abs(mode[0].item() - (-2.0)) < 0.05 and abs(mode[1].item()) < 0.05


def test_mode_aware_of_a_unimodal_distribution_is_its_mean(tok):
    """With one mode, mode-aware decoding agrees with the expectation."""
    q = tok.dense_labels(torch.tensor([[1.3, -0.7]]))[0]
    assert torch.allclose(tok.mode_aware(q[None])[0], tok.expectation(q), atol=1e-3)


def test_bad_trajectory_shapes_raise(tok):
    """Wrong pose counts and NaN are refused with a message."""
    with pytest.raises(ValueError, match="40 poses"):
        tok.encode(np.zeros((12, 2)), V0)
    with pytest.raises(ValueError, match="finite"):
        tok.encode(np.full((40, 2), np.nan), V0)


def test_lateral_shift_moves_only_sideways(tok):
    """shift_laterally adds the offset at the horizon and nothing at the start."""
    p = tok.shift_laterally(TRAJECTORIES["straight"], 2.0)
    assert abs(p[-1, 1] - 2.0) < 1e-9 and abs(p[0, 1]) < 1e-3
    assert np.allclose(p[:, 0], TRAJECTORIES["straight"][:, 0])


def test_the_tube_holds_the_prototypes_near_the_controls():
    """``tube``: the grid's prototypes within the half-width of the controls on both axes (the
    nearest one where the tube is narrower than a step); ``draw_in_tube`` draws inside it."""
    tok = ActionTokenizer(ModelConfig.from_name("test"))
    controls = torch.tensor([[0.02, -0.5], [-9.0, 1.3], [3.95, -2.21]], dtype=torch.float64)
    for w in (0.0, 0.05, 0.3, 1.0):
        lo, hi = tok.tube(controls, w)
        mask = tok.tube_mask(lo, hi)
        gap = (tok.centres[None, :, None] - controls.clamp(-tok.accel_max, tok.accel_max)[:, None]).abs()  # (3, G, 2)
        axis = (gap <= w + 1e-9) | (gap == gap.min(1, keepdim=True).values)  # per axis: within w, or the nearest
        assert torch.equal(mask, (axis[:, :, None, 0] & axis[:, None, :, 1]).flatten(1))
        drawn = tok.draw_in_tube(lo, hi, torch.Generator().manual_seed(0))
        assert mask[torch.arange(3), drawn].all()
