"""The evaluation's curve-speed response against plans whose answer to the car's speed is known:
plans that keep the log's path read 1, plans that keep its sideways acceleration 1 / slower^2."""

from types import SimpleNamespace

import numpy as np
import pytest

from model_core import Scene
from training import probes


def _arc(speed: float, curvature: float, steps: int = 40, dt: float = 0.1) -> np.ndarray:
    """(steps, 3) ego-frame poses along a circle of this curvature (left positive) at this speed."""
    s = speed * dt * np.arange(1, steps + 1)
    heading = curvature * s
    return np.stack([np.sin(heading) / curvature, (1 - np.cos(heading)) / curvature, heading], axis=1)


def _data():
    """Scenes at 8 m/s on circles of 20 m to the left and 25 m to the right, and a straight one
    (not a curve: left out)."""
    out = []
    for scenario, k in (("roundabout", 1 / 20), ("racetrack", -1 / 25), ("highway-sparse", 1e-4)):
        rec = SimpleNamespace(future=_arc(8.0, k), velocity=np.array([8.0, 0.0]), curvature=k)
        out.append((SimpleNamespace(meta={"scenario": scenario}), rec))
    return out


def _planner(keep: str):
    """plan_all for the records behind the scenes: the log's path at the scene's speed, or the
    log's sideways acceleration (speed^2 * curvature) at the scene's speed."""

    def plan_all(engine, scenes, options):
        out = []
        for sc in scenes:
            rec = sc.frames  # the record rides along in the scene (see to_scene below)
            v = float(np.hypot(*sc.velocity))
            k = rec.curvature if keep == "path" else rec.curvature * 64.0 / v**2
            poses = _arc(v, k)
            acc = np.stack([np.zeros(40), np.full(40, v**2 * k)], axis=1)
            out.append(SimpleNamespace(samples=[SimpleNamespace(poses=poses, accelerations=acc)]))
        return out

    return plan_all


@pytest.mark.parametrize("keep, ratio", [("path", 1.0), ("sideways", 1 / 0.49)])
def test_curve_speed_response_reads_what_the_plans_keep(monkeypatch, keep, ratio):
    monkeypatch.setattr(probes, "to_scene", lambda ep, rec: Scene(velocity=tuple(rec.velocity), frames=rec))
    monkeypatch.setattr(probes, "plan_all", _planner(keep))
    r = probes.curve_speed_response(None, _data(), slower=0.7)
    assert r["scenes"] == 2 and r["by_scenario"] == {"racetrack": 1, "roundabout": 1}
    assert r["ratio"] == pytest.approx(ratio, rel=0.02)
    assert r["ratio_same_sideways_acceleration"] == pytest.approx(1 / 0.49)
    assert r["model_curvature"] == pytest.approx(r["log_curvature"], rel=0.02)  # toward the curve, both signs
    if keep == "path":
        assert r["model_ay_slower"] == pytest.approx(0.49 * r["model_ay"])
    else:
        assert r["model_ay_slower"] == pytest.approx(r["model_ay"])


def test_chord_curvature_of_circles():
    for k in (1 / 15, -1 / 40, 1 / 200):
        assert probes.chord_curvature(_arc(8.0, k)) == pytest.approx(k, rel=1e-6)
    assert probes.chord_curvature(_arc(8.0, 1e-9)) == pytest.approx(0.0, abs=1e-6)
