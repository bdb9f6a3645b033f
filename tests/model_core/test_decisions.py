import numpy as np
import pytest
import torch

from model_core import ActionTokenizer, DecisionVocabulary, ModelConfig


@pytest.fixture(scope="module")
def vocab():
    return DecisionVocabulary(ModelConfig.from_name("tiny"))


def test_vocabulary_has_400_meaningful_decisions(vocab):
    """20 lateral x 20 longitudinal, each with a meaning and a coarse trajectory: its speed profile
    driven along its arc."""
    assert vocab.size == 400
    m = vocab.meaning(0)
    assert m.lateral.startswith("right") and m.longitudinal.startswith("brake")
    m = vocab.meaning(399)
    assert m.lateral.startswith("left") and m.longitudinal.startswith("accelerate")
    traj = vocab.trajectories(10.0)
    assert traj.shape == (400, 40, 3)
    i, j = vocab.split(103)
    k, acc = vocab.curvatures[i], vocab.longitudinal_accels[j]
    assert k < 0 and acc < 0
    t = 0.1 * np.arange(1, 41)
    arc = np.cumsum(np.maximum(0.0, 10.0 + acc * t) * 0.1)
    assert np.allclose(traj[103, :, 2], k * arc)  # heading turns with the distance travelled
    centre = np.array([0.0, 1.0 / k])  # every pose lies on the circle of radius 1/|k|
    assert np.allclose(np.linalg.norm(traj[103, :, :2] - centre, axis=1), 1.0 / abs(k))
    steps = np.linalg.norm(np.diff(traj[103, :, :2], axis=0), axis=1)
    assert np.allclose(steps, np.diff(arc), rtol=1e-3)  # chords of the arc at the profile's speed
    straight = vocab.trajectories(10.0)[10 * 20 + 19]  # the gentlest left arc, accelerating
    assert 0 < straight[-1, 1] < 0.5 and np.isclose(straight[-1, 0], np.sum(10.0 + 2.0 * t) * 0.1, atol=0.1)


def test_path_primitives_span_lane_changes_to_tight_turns(vocab):
    """Curvatures are symmetric, include a near-straight pair and reach a 15 m radius."""
    k = vocab.curvatures
    assert np.allclose(k, -k[::-1]) and np.all(np.diff(k) > 0)
    assert abs(k).min() < 1e-3 and np.isclose(abs(k).max(), 1 / 15)
    assert vocab.meaning(10 * 20 + 5).lateral == "keep, drifting left"
    assert vocab.meaning(9 * 20 + 5).lateral == "keep, drifting right"
    meanings = {(m.lateral, m.longitudinal) for m in map(vocab.meaning, range(vocab.size))}
    assert len(meanings) == vocab.size  # each decision reads differently
    assert vocab.meaning(19 * 20).lateral == "left, radius 15 m"


def test_winner_take_all_label(vocab):
    """The label is the decision whose coarse trajectory scores best."""
    target = vocab.trajectories(10.0)[211]
    label, scores = vocab.label(lambda trajs: -np.abs(trajs[..., :2] - target[..., :2]).sum((1, 2)), 10.0)
    assert label == 211 and scores.shape == (400,)


def test_top_d(vocab):
    """top_d returns the best D indices, best first; bad D is refused."""
    scores = np.arange(400.0)
    assert list(vocab.top_d(scores, 3)) == [399, 398, 397]
    with pytest.raises(ValueError, match="top-D"):
        vocab.top_d(scores, 0)
    with pytest.raises(ValueError, match="decision index"):
        vocab.meaning(400)


def test_accelerations_integrate_to_the_coarse_trajectories(vocab):
    """A decision's controls, integrated by the action tokenizer from the speed, drive its coarse
    trajectory where they stay inside the action grid (within 1 m at 4 s: the integrator's 0.1 s
    steps against the exact arc)."""
    tok = ActionTokenizer(ModelConfig.from_name("test"))
    acc = vocab.accelerations(10.0)
    inside = np.flatnonzero((np.abs(acc) <= 4.0).all(axis=(1, 2)))
    assert len(inside) > 100
    poses = tok.integrate(torch.from_numpy(acc[inside]), torch.tensor([[10.0, 0.0]] * len(inside))).numpy()
    err = np.linalg.norm(poses[..., :2] - vocab.trajectories(10.0)[inside][..., :2], axis=-1)
    assert err.max() < 1.0 and err.mean() < 0.3, (err.max(), err.mean())


def test_index_inverts_split():
    vocab = DecisionVocabulary(ModelConfig.from_name("test"))
    assert all(vocab.index(*vocab.split(d)) == d for d in range(vocab.size))
    with pytest.raises(ValueError):
        vocab.index(vocab.n_lat, 0)


def test_curvature_profiles_drive_their_curvature_along_the_path():
    """A vocabulary of curvature profiles: a profile that holds one curvature drives that arc (the
    arcs' own trajectories, to rounding); one that eases from a 20 m radius to straight turns by
    the profile's integral and ends heading as it turned; the controls' a_y is speed^2 x the
    curvature where the car is; the meaning reads from start to end; bad profiles are refused."""
    cfg = ModelConfig.from_name("tiny")
    arcs = DecisionVocabulary(cfg)
    held = DecisionVocabulary(cfg, np.repeat(arcs.curvatures[:, None], 3, axis=1))
    assert np.allclose(held.trajectories(8.0), arcs.trajectories(8.0), atol=1e-9)
    assert np.allclose(held.accelerations(8.0), arcs.accelerations(8.0), atol=1e-12)
    profiles = np.zeros((20, 2))
    profiles[0] = [1 / 20, 0.0]  # left 20 m, easing to straight
    eased = DecisionVocabulary(cfg, profiles)
    j = eased.n_lon // 2  # a speed profile near holding speed
    d = eased.index(0, j)
    traj = eased.trajectories(8.0)[d]
    length = np.sum(np.maximum(0.0, 8.0 + eased.longitudinal_accels[j] * 0.1 * np.arange(1, 41)) * 0.1)
    assert np.isclose(traj[-1, 2], length / 20 / 2, rtol=1e-3)  # the mean curvature times the length
    ay = eased.accelerations(8.0)[d][:, 1]
    assert ay[0] > ay[20] > ay[-1] >= 0 and np.isclose(ay[0], 8.0**2 / 20, rtol=1e-6)
    assert eased.meaning(d).lateral == "left, radius 20 m to keep, drifting right"
    with pytest.raises(ValueError, match="path_profiles"):
        DecisionVocabulary(cfg, np.zeros((19, 2)))
    with pytest.raises(ValueError, match="path_profiles"):
        DecisionVocabulary(cfg, np.full((20, 2), 0.2))
