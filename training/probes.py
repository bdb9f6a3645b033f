"""Response probes of a checkpoint's plans: to a car set off its lane (lane response), to the
expert's braking (braking response), and to a slower ego state in curves (curve speed)."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from model_core import PlanOptions
from model_core.policy import decision_prefix

from .common import BRAKE_MPS2
from .eval_scenes import plan_all, test_scenes, to_scene
from .log_format import Episode, scene_at
from .scoring import arc_length
from .sim.env import SCENARIOS, make_env
from .sim.expert import install_expert
from .sim.forks import offset_log
from .sim.record import log_meta

# ----------------------------------------------------------------------------- lane response
LANE_CASES = tuple((lat, 0.0) for lat in (-1.5, -1.0, -0.5, 0.5, 1.0, 1.5)) + tuple(
    (0.0, h) for h in (-0.04, -0.02, 0.02, 0.04)
)
LANE_SCENARIOS = ("highway-sparse", "highway-3lane")


def lane_response(engine, seeds: list[int], scenarios=LANE_SCENARIOS, cases=LANE_CASES, after_s: float = 3.0) -> dict:
    """How the model answers a car off its lane's centre or direction, the state its closed-loop
    drift reaches: on each episode, after the expert's first ``after_s`` seconds, the car is
    carried 1 s along a line ending ``lateral`` m off the lane's centre, turned ``heading`` rad
    off its direction (each case of ``cases``, left positive; ``offsets.offset_log``), and the
    model plans from that second's frames and motion; the label is the keep-lane expert's way
    back. Reported: the sideways position at 2 s of the plans against the labels' (slope and
    correlation over every case; 1 is the expert's answer, 0 no answer), the mean error there,
    and the mean of each over the cases."""
    model, label, rows = [], [], []
    for scenario in scenarios:
        for seed in seeds:
            env, _ = make_env(scenario)
            env.reset(seed=seed)
            expert = install_expert(env, SCENARIOS[scenario].get("expert_speed"))
            for _ in range(round(after_s / 0.1)):
                env.step(np.zeros(2, dtype=np.float32))
            meta = log_meta(scenario, seed)
            for lateral, heading in cases:
                log = offset_log(env, list(expert.route or []), float(expert.target_speed), lateral, heading)
                if log is None:
                    continue
                ep = Episode(Path(f"{scenario}-{seed}"), meta, **log)
                rec = scene_at(ep, 2)
                plan = engine.plan([to_scene(ep, rec)], PlanOptions(rounds=3))[0].samples[0].poses
                model.append(float(plan[19, 1]))
                label.append(float(rec.future[19, 1]))
                rows.append((lateral, heading))
            env.close()
    model_y, label_y = np.array(model), np.array(label)
    slope = float(np.polyfit(label_y, model_y, 1)[0])
    by_case = {}
    for case in cases:
        m = np.array([r == case for r in rows])
        if m.any():
            by_case[f"{case[0]:+.1f} m {case[1]:+.2f} rad"] = {
                "label_y2": float(label_y[m].mean()),
                "model_y2": float(model_y[m].mean()),
            }
    return {
        "states": len(rows),
        "slope_y2": slope,
        "correlation_y2": float(np.corrcoef(label_y, model_y)[0, 1]),
        "error_y2_m": float(np.abs(model_y - label_y).mean()),
        "by_case": by_case,
        "scenarios": list(scenarios),
        "seeds": seeds,
    }


# ----------------------------------------------------------------------------- braking response
def braking_response(engine, logs: str, split: str, seed: int = 0) -> dict:
    """How the model answers the expert's braking (a closing lead car, a merge, a roundabout's
    entry): every scene of the split whose future brakes (its labelled mean longitudinal
    acceleration over 4 s below -BRAKE_MPS2, the same rule as ``train --brake-weight``), and as many
    steady ones (within 0.2 m/s^2 of holding speed) drawn at random. Reported: the mean
    acceleration over 4 s of the plans and of the logs on the braking scenes, the slope and
    correlation of the one against the other over both sets (1 is the log's answer, 0 no answer),
    and the error of the distance covered in 4 s on the braking scenes, against constant velocity
    (only the count where fewer than two scenes brake)."""
    data = test_scenes(engine, logs, split, 1, None)
    tok = engine.tokenizer
    log_a = np.array([tok.trajectory_to_accelerations(rec.future, rec.velocity)[:, 0].mean() for _, rec in data])
    braking = np.flatnonzero(log_a < -BRAKE_MPS2)
    if len(braking) < 2:  # nothing to fit
        return {"braking_scenes": len(braking)}
    steady = np.flatnonzero(np.abs(log_a) < 0.2)
    steady = np.random.default_rng(seed).choice(steady, min(len(steady), len(braking)), replace=False)
    pick = np.concatenate([braking, np.sort(steady)])
    plans = plan_all(engine, [to_scene(*data[i]) for i in pick], PlanOptions(rounds=3))
    model_a = np.array([r.samples[0].accelerations[:, 0].mean() for r in plans])
    n = len(braking)
    log_s = np.array([arc_length(data[i][1].future)[-1] for i in braking])
    model_s = np.array([arc_length(r.samples[0].poses)[-1] for r in plans[:n]])
    cv_s = np.array([4.0 * np.hypot(*data[i][1].velocity) for i in braking])
    return {
        "braking_scenes": n,
        "steady_scenes": len(steady),
        "log_accel": float(log_a[braking].mean()),
        "model_accel": float(model_a[:n].mean()),
        "slope": float(np.polyfit(log_a[pick], model_a, 1)[0]),
        "correlation": float(np.corrcoef(log_a[pick], model_a)[0, 1]),
        "distance_error_4s_m": float(np.abs(model_s - log_s).mean()),
        "constant_velocity_distance_error_4s_m": float(np.abs(cv_s - log_s).mean()),
        "by_scenario": dict(sorted(Counter(data[i][0].meta["scenario"] for i in braking).items())),
    }


def chord_curvature(poses: np.ndarray, steps: int = 20) -> np.ndarray:
    """(..., T, 2+) ego-frame poses -> (...,) signed curvature (1/m, left positive) of the circle
    through the car, tangent to its x axis, and the pose after ``steps`` steps (2 s at 10 Hz)."""
    x, y = poses[..., steps - 1, 0], poses[..., steps - 1, 1]
    return 2.0 * y / np.maximum(x**2 + y**2, 1e-6)


def curve_speed_response(engine, data, slower: float = 0.7, min_curvature: float = 0.02) -> dict:
    """How the plans in a curve answer the speed the model is given: every scene whose log curves
    (its 2 s chord curvature at least ``min_curvature``, a 50 m radius) planned as it is and again
    with the ego state's velocity times ``slower``, the context frames unchanged (they still show
    the car at its own speed). The same path driven slower needs less sideways acceleration: the
    ratio of the slower plans' curvature to the others' is 1 where the plans keep the path at the
    speed they are given, and 1 / slower^2 (2.04 at 0.7) where they keep the sideways acceleration
    (the velocity input not read, or read only through the frames). Reported: the mean curvatures
    (the log's, the plans' at both speeds, toward the log's curve), that ratio (of the means), the
    plans' mean sideways acceleration over 2 s at both speeds, and the scenes per scenario."""
    k_logs = chord_curvature(np.stack([rec.future for _, rec in data])) if data else np.zeros(0)
    pick = np.flatnonzero(np.abs(k_logs) >= min_curvature)
    if not len(pick):
        return {"scenes": 0}
    curves, sign = [data[i] for i in pick], np.sign(k_logs[pick])  # toward the log's curve
    scenes = [to_scene(ep, rec) for ep, rec in curves]
    slow = [dataclasses.replace(sc, velocity=tuple(slower * np.array(sc.velocity))) for sc in scenes]
    options = PlanOptions(rounds=3)
    plans = {}
    for name, batch in (("fast", scenes), ("slow", slow)):
        samples = [r.samples[0] for r in plan_all(engine, batch, options)]
        plans[name] = (
            float(np.mean(sign * chord_curvature(np.stack([s.poses for s in samples])))),
            float(np.mean(sign * np.array([s.accelerations[:20, 1].mean() for s in samples]))),
        )
    (k_fast, ay_fast), (k_slow, ay_slow) = plans["fast"], plans["slow"]
    return {
        "scenes": len(curves),
        "slower": slower,
        "log_curvature": float(np.abs(k_logs[pick]).mean()),
        "model_curvature": k_fast,
        "model_curvature_slower": k_slow,
        "ratio": k_slow / k_fast,
        "ratio_same_sideways_acceleration": 1.0 / slower**2,
        "model_ay": ay_fast,
        "model_ay_slower": ay_slow,
        "by_scenario": dict(sorted(Counter(ep.meta["scenario"] for ep, _ in curves).items())),
    }


# ----------------------------------------------------------------------------- decision following
def reachable_trajectories(engine, speed: float) -> np.ndarray:
    """What every decision asks for within the action grid (size, 40, 3): its coarse controls
    (``DecisionVocabulary.accelerations``) clipped to [-accel_max, accel_max] and integrated, as
    a plan's tokens are. The coarse trajectory itself can lie far outside (a 15 m radius at
    17 m/s needs 19 m/s^2 sideways)."""
    tok = engine.tokenizer
    acc = torch.from_numpy(engine.decisions.accelerations(speed)).clamp(-tok.accel_max, tok.accel_max)
    vel = torch.tensor([[speed, 0.0]], dtype=torch.float64).expand(len(acc), 2)
    return tok.integrate(acc, vel).numpy()


def decision_following(engine, scenes, top_d: int = 16, batch: int = 32) -> dict:
    """Do the plans follow the decision they are given? Every scene is planned under each of its
    top-D decisions (by the model's own p(D | C)) forced through ``PlanOptions(decision=)``, once
    as served (the argmax), and once under the argmax decision's path with the hardest braking
    profile (-4 m/s^2). Reported, at 4 s over the forced top-D plans: the spread of their end
    points (mean distance from their mean, per scene) against the spread of what those decisions
    ask for within the action grid (``reachable_trajectories``) and of their coarse trajectories;
    the following error, how far a plan's offset from the argmax plan is from its decision's
    offset from the argmax decision (both reachable); the mean distance of a plan to its
    decision's reachable and coarse trajectories and to the argmax plan; the slope of the plans'
    mean longitudinal acceleration over 4 s against their decisions'; and for the braking
    decisions, the plans' mean longitudinal acceleration against the served plans' and the
    share of them that brake (mean a_x below -BRAKE_MPS2). A policy that ignores its decisions has
    a plan spread near 0 and a following error near the reachable spread."""
    vocab = engine.decisions
    with torch.inference_mode():
        _, _, dprobs = decision_prefix(
            engine.runs, engine.runs.policy_layout, engine.runs.context(scenes), use_cache=False
        )
    tops = [vocab.top_d(p.float().cpu().numpy(), top_d) for p in dprobs]
    argmax = [int(p.argmax()) for p in dprobs]
    hardest = int(np.argmin(vocab.longitudinal_accels))
    brake = [vocab.index(vocab.split(d)[0], hardest) for d in argmax]
    jobs = [(i, int(d)) for i, top in enumerate(tops) for d in top]
    jobs += [(i, None) for i in range(len(scenes))] + list(enumerate(brake))
    plans = []
    for k in range(0, len(jobs), batch):
        part = jobs[k : k + batch]
        opts = [PlanOptions(rounds=3) if d is None else PlanOptions(rounds=3, decision=d) for _, d in part]
        plans += [r.samples[0] for r in engine.plan([scenes[i] for i, _ in part], opts)]
    S, D = len(scenes), top_d
    forced, served, braking = plans[: S * D], plans[S * D : S * D + S], plans[S * D + S :]
    end = np.stack([p.poses[-1, :2] for p in forced]).reshape(S, D, 2)
    ax = np.array([p.accelerations[:, 0].mean() for p in forced]).reshape(S, D)
    speeds = [float(np.hypot(*sc.velocity)) for sc in scenes]
    reach_all = [reachable_trajectories(engine, v)[:, -1, :2] for v in speeds]
    reach = np.stack([r[top] for r, top in zip(reach_all, tops, strict=True)])
    coarse = np.stack([vocab.trajectories(v)[top][:, -1, :2] for v, top in zip(speeds, tops, strict=True)])
    arg_end = np.stack([p.poses[-1, :2] for p in served])[:, None]
    arg_reach = np.stack([r[p.decision_index] for r, p in zip(reach_all, served, strict=True)])[:, None]
    decision_ax = np.stack([vocab.longitudinal_accels[top % vocab.n_lon] for top in tops])
    brake_ax = np.array([p.accelerations[:, 0].mean() for p in braking])

    def spread(points: np.ndarray) -> float:
        return float(np.linalg.norm(points - points.mean(1, keepdims=True), axis=-1).mean())

    def dist(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.linalg.norm(a - b, axis=-1).mean())

    return {
        "scenes": S,
        "top_d": D,
        "plan_spread_4s_m": spread(end),
        "reachable_spread_4s_m": spread(reach),
        "coarse_spread_4s_m": spread(coarse),
        "following_error_4s_m": dist(end - arg_end, reach - arg_reach),
        "to_own_reachable_4s_m": dist(end, reach),
        "to_own_coarse_4s_m": dist(end, coarse),
        "to_argmax_plan_4s_m": dist(end, arg_end),
        "accel_slope": float(np.polyfit(decision_ax.ravel(), ax.ravel(), 1)[0]),
        "braking_decision_accel": float(vocab.longitudinal_accels.min()),
        "braking_plan_accel": float(brake_ax.mean()),
        "served_plan_accel": float(np.mean([p.accelerations[:, 0].mean() for p in served])),
        "braking_plans_share": float((brake_ax < -BRAKE_MPS2).mean()),
    }
