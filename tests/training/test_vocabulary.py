"""Path primitives from the expert's paths (``training.vocabulary``): profiles and their clusters."""

import numpy as np

from model_core import DecisionVocabulary, ModelConfig
from training.closed_loop import closed_summary
from training.oracle import table, vocabulary
from training.sim.env import SCENARIOS
from training.vocabulary import cluster, path_profile


def test_a_paths_profile_is_its_curvature_along_it():
    """An arc's profile holds its curvature; a path easing from a 25 m radius to straight reads
    1/25 at its start and about 0 at its end; a stop has none."""
    cfg = ModelConfig.from_name("tiny")
    profiles = np.zeros((20, 2))
    profiles[3] = [-1 / 25, -1 / 25]
    profiles[4] = [1 / 25, 0.0]
    vocab = DecisionVocabulary(cfg, profiles)
    j = 13
    arc = path_profile(vocab.trajectories(9.0)[vocab.index(3, j)][:, :2])
    assert np.allclose(arc, -1 / 25, atol=2e-3)
    eased = path_profile(vocab.trajectories(9.0)[vocab.index(4, j)][:, :2])
    assert abs(eased[0] - 1 / 25) < 3e-3 and abs(eased[-1]) < 3e-3 and np.all(np.diff(eased) < 0)
    assert path_profile(np.zeros((40, 2)) + 0.01) is None


def test_clusters_cover_each_scenarios_paths_and_keep_a_straight_pair():
    """Two scenarios of very different sizes weigh alike: both shapes get centres near them; two
    centres stay straight; the result is sorted by mean curvature."""
    rng = np.random.default_rng(0)
    ring = np.array([0.05, 0.05, 0.05]) + 0.002 * rng.standard_normal((50, 3))
    road = np.array([0.0, 0.004, -0.004]) + 0.0005 * rng.standard_normal((5000, 3))
    c = cluster([ring, road], 6)
    assert c.shape == (6, 3) and np.all(np.diff(c.mean(1)) >= 0)
    assert np.abs(c - ring.mean(0)).max(1).min() < 0.005
    assert np.abs(c - road.mean(0)).max(1).min() < 0.002
    assert (np.abs(c).max(1) < 1e-6).sum() == 2


def test_the_oracle_reads_a_named_or_a_clustered_vocabulary_and_tables_its_report(tmp_path):
    """``training.oracle``: a ``PATH_SETS`` name or a JSON file of profiles; the report's table has
    a row per policy and a column per scenario and overall."""
    cfg = ModelConfig.from_name("tiny")
    assert np.isclose(vocabulary(cfg, "arcs-8m").curvatures.max(), 1 / 8)
    path = tmp_path / "p.json"
    path.write_text('{"path_profiles": ' + str([[0.01, -0.01]] * 20) + "}")
    assert vocabulary(cfg, str(path)).profiles.shape == (20, 2)
    ep = {"collision": False, "offroad": True, "progress_m": 10.0, "mean_speed": 5.0}
    s = closed_summary([ep, {**ep, "offroad": False}])
    report = {"oracle": {**s, "by_scenario": {sc: s for sc in SCENARIOS}}}
    lines = table(report).splitlines()
    assert len(lines) == 3 and lines[2].count("0% / 50%, 5.0") == len(SCENARIOS) + 1
