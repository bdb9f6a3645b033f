import numpy as np
import pytest

from model_core import DecisionVocabulary, ModelConfig


@pytest.fixture(scope="module")
def vocab():
    return DecisionVocabulary(ModelConfig.from_name("tiny"))


def test_vocabulary_has_400_meaningful_decisions(vocab):
    """20 lateral x 20 longitudinal, each with a meaning and a coarse trajectory."""
    assert vocab.size == 400
    m = vocab.meaning(0)
    assert m.lateral.startswith("right") and m.longitudinal.startswith("brake")
    m = vocab.meaning(399)
    assert m.lateral.startswith("left") and m.longitudinal.startswith("accelerate")
    traj = vocab.trajectories(10.0)
    assert traj.shape == (400, 40, 3)
    i, j = vocab.split(137)
    assert np.isclose(traj[137, -1, 1], vocab.lateral_offsets[i] * min(1.0, traj[137, -1, 0] / 20.0))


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
