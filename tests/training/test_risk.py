"""The risk's calibration (``training.risk``): the logistic fit, the expected calibration error
and its reliability table, the report of unsafe against safe."""

import numpy as np
import pytest
import torch

from model_core.config import RISK_FEATURES
from training.risk import calibration, features, fit_weights, risk_report


def test_the_fit_recovers_a_known_logistic_and_is_calibrated_on_its_own_data():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(size=(6000, 3)))
    true = torch.tensor([2.0, -1.0, 0.0], dtype=torch.float64)
    p = torch.sigmoid(x @ true - 0.5)
    y = torch.from_numpy(rng.random(6000)) < p
    w = fit_weights(x, y)
    assert np.allclose(w, [2.0, -1.0, 0.0, -0.5], atol=0.15)
    fitted = torch.sigmoid(x @ torch.tensor(w[:-1], dtype=torch.float64) + w[-1]).numpy()
    assert calibration(fitted, y.numpy())["ece"] < 0.03
    assert calibration(np.full(6000, 0.9), y.numpy())["ece"] > 0.3  # overconfident


def test_calibration_bins_count_and_weigh_every_item():
    p = np.array([0.05, 0.05, 0.15, 0.95, 0.95, 0.95, 0.95])
    u = np.array([0, 0, 1, 1, 1, 1, 0], bool)
    c = calibration(p, u)
    assert [b["count"] for b in c["reliability"]] == [2, 1, 4]
    assert c["reliability"][2]["unsafe"] == 0.75 and c["reliability"][2]["risk"] == pytest.approx(0.95)
    assert c["ece"] == pytest.approx((2 * 0.05 + 1 * 0.85 + 4 * 0.2) / 7)


def test_the_report_judges_unsafe_against_safe_and_leaves_the_middle_out():
    def row(sc, unsafe, pdms, surprise, distance, risk):
        check = {"no_contact": 1.0, "time_on_road": 1.0, "no_ttc": 1.0, "road_margin": 3.0}
        return {"scenario": sc, "unsafe": unsafe, "pdms": pdms, "surprise": surprise, "distance_m": distance,
                "risk": risk, "scene_check": check, "conditioned_distance_m": distance}  # fmt: skip

    rows = [
        row("merge", True, 0.0, 0.1, 5.0, 0.9),
        row("merge", False, 0.9, 0.2, 1.0, 0.1),
        row("merge", False, 0.5, 0.9, 9.0, 0.5),  # neither: in the calibration, not in the AUROC
        row("roundabout", True, 0.0, 0.3, 2.0, 0.8),
        row("roundabout", False, 1.0, 0.4, 3.0, 0.3),
    ]
    r = risk_report(rows)
    assert (r["unsafe"], r["safe"], r["counterfactuals"]) == (2, 2, 5)
    assert r["risk"] == 1.0 and r["surprise"] == 0.25 and r["distance_m"] == 0.75
    assert r["by_scenario"]["merge"]["risk"] == 1.0 and r["by_scenario"]["roundabout"]["surprise"] == 0.0
    assert sum(b["count"] for b in r["calibration"]["reliability"]) == 5
    x = features(rows)
    assert x.shape == (5, len(RISK_FEATURES)) and (x[:, RISK_FEATURES.index("contact")] == 0).all()
