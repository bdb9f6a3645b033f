"""The oracle: the yardstick of the decision vocabulary.

At each replan the simulator is forked and the expert drives the copy 4 s from the car's state
(``expert_future``): the other cars' boxes over those 4 s, as they drive on around the expert, are
the privileged future no policy has. Every decision's coarse trajectory is scored against it by
the project's scorer (``scoring.label_decision``: by ``scoring.rank``, the graded score of what the
closed loop punishes, or by PDMS; ties to the one nearest the expert's own path), and the best is
followed by the closed loop's controller (``driver.PlanFollower``).
A model that only chooses decisions cannot drive better than this (up to the scorer's own
blind spots: it judges 4 s against cars that do not react to the candidate).
"""

from __future__ import annotations

import numpy as np

from model_core.decisions import DecisionVocabulary

from ..log_format import RASTER, ego_heading, to_ego
from ..scoring import ScoringScene, label_decision
from .env import drivable_raster
from .expert import HORIZON_STEPS, expert_future
from .record import LogRows


def privileged_scene(env, route: list, target_speed: float) -> ScoringScene:
    """The scorer's view of the car's next 4 s from the simulator now, in the car's ego frame:
    the other cars now and as they drive on with the expert at the wheel of a fork of the
    simulator (non-reactive to the candidates), the drivable area around the car, and the
    expert's own path as the progress reference. The simulator is left as it was."""
    u = env.unwrapped
    car = u.vehicle
    rows = LogRows()
    rows.add_step(u)
    rows += expert_future(env, route, target_speed, frames=False, lean=True)
    ego, ag = np.array(rows.ego), np.stack(rows.agents)
    if len(ego) < HORIZON_STEPS + 1:  # the episode ends inside the horizon: the last state held
        pad = HORIZON_STEPS + 1 - len(ego)
        ego = np.concatenate([ego, np.repeat(ego[-1:], pad, 0)])
        ag = np.concatenate([ag, np.repeat(ag[-1:], pad, 0)])
    pos, th = np.asarray(car.position, dtype=np.float64), float(car.heading)
    agents = np.full(ag.shape[:2] + (5,), np.nan)
    agents[..., :2] = to_ego(ag[..., :2], pos, th)
    agents[..., 2] = ego_heading(ag[..., 2], th)
    agents[..., 3:5] = ag[..., 4:6]
    reference = np.concatenate([to_ego(ego[1:, :2], pos, th), ego_heading(ego[1:, 2], th)[:, None]], axis=1)
    nx, ny = RASTER["raster_nx"], RASTER["raster_ny"]
    raster = np.unpackbits(drivable_raster(u.road, pos, th))[: nx * ny].reshape(nx, ny).astype(bool)
    velocity = to_ego(pos + np.asarray(car.velocity, dtype=np.float64), pos, th)
    return ScoringScene.from_arrays(agents, raster, RASTER, reference, velocity)


class OracleChoice:
    """The oracle's pick at each replan: the scene it judged, every decision's scores, the best."""

    def __init__(self, vocab: DecisionVocabulary, by: str = "rank") -> None:
        self.vocab, self.by = vocab, by
        self.history: list[dict] = []

    def __call__(self, env, route: list, target_speed: float) -> np.ndarray:
        """The best decision's coarse trajectory (40, 3) for the car now (its ego frame)."""
        speed = float(env.unwrapped.vehicle.speed)
        scene = privileged_scene(env, route, target_speed)
        best, scores = label_decision(self.vocab, scene, speed, by=self.by)
        self.history.append({"decision": best, "score": float(scores[best]), "all_zero": bool(scores.max() <= 0)})
        return self.vocab.trajectories(speed)[best]
