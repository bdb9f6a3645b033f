"""Evaluation of a checkpoint on the test split (``--split val`` to choose between checkpoints):
tables printed, JSON and PNG plots written.

    python -m training.evaluate --checkpoint checkpoints/default --logs data/logs --out runs/default/eval

- open loop: L2 at 1-4 s, a_x/a_y errors, PDMS (and sub-scores) of the model's plans against the
  log's own trajectory and a constant-velocity baseline;
- the paper's scheduler table: full_replace R1/R3, replace_confidence R1-R3, replace_js_entropy
  R2-R3, replace_js_freeze R4/R6, mean L2 and PDMS;
- closed loop: the model drives highway-env (replanning every 0.5 s, a pure-pursuit and speed
  controller follows the plan from where the car is), collisions, off-road (off every lane of the
  road network), progress and mean speed, against the IDM expert and constant velocity;
- world model: imagined futures (the log's actions) against the real future frames: token
  accuracy and PSNR, and a PNG strip;
- surprise: lateral counterfactual sweeps of held-out scenes scored by PDMS and by surprise, and
  the Spearman correlation between them;
- lane response: the car set off its lane's centre or direction on the highways, the model's
  plans against the keep-lane expert's way back (slope 1 is the expert's answer, 0 none);
- braking response: the plans' mean acceleration against the log's where the log brakes;
- curve speed: the scenes in curves planned again with 70% of the car's velocity in the ego state
  (frames as they are), the plans' curvature against the one at its speed (1: the same path,
  slower; 2: the same sideways acceleration).
Everything goes through the engine's public calls, pixels through the checkpoint's tokenizer.
To screen checkpoints closed loop: ``--split val --skip open_loop schedulers world surprise lane_response
braking curve_speed --policies model --closed-loop-seeds 20``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from model_core import Actions, EditOptions, LateralShift, PlanOptions, Scene, load_checkpoint

from .common import BRAKE_MPS2, load_worker_engine
from .logs import Episode, episodes, scene_at, split_seeds
from .scoring import ScoringScene, arc_length, score
from .sim.driver import POLICIES, drive, resized
from .sim.env import SCENARIOS, make_env
from .sim.expert import install_expert
from .sim.forks import offset_log
from .sim.record import log_meta

SCHEDULER_TABLE = [
    ("full_replace", 1),
    ("full_replace", 3),
    ("replace_confidence", 1),
    ("replace_confidence", 2),
    ("replace_confidence", 3),
    ("replace_js_entropy", 2),
    ("replace_js_entropy", 3),
    ("replace_js_freeze", 4),
    ("replace_js_freeze", 6),
]
HORIZONS = (1, 2, 3, 4)
SECTIONS = ("open_loop", "closed_loop", "schedulers", "world", "surprise", "lane_response", "braking", "curve_speed")
OFFSETS = (-6.0, -4.0, -2.0, -1.0, 0.0, 1.0, 2.0, 4.0, 6.0)


def test_scenes(engine, logs: str, split: str, every: int, limit: int | None):
    cfg = engine.cfg
    out = []
    for p in episodes(logs, split):
        ep = Episode.load(p)
        if ep.meta.get("perturbed"):  # recovery data for training; the test is clean driving
            continue
        for f in range(0, len(ep.frame_steps), every):
            rec = scene_at(
                ep,
                f,
                cfg.n_context_frames,
                round(cfg.future_frame_interval_s / 0.5),
                cfg.n_future_frames,
                cfg.n_action_tokens,
            )
            if rec is not None:
                out.append((ep, rec))
    if limit is not None and len(out) > limit:
        pick = np.random.default_rng(0).choice(len(out), limit, replace=False)
        out = [out[i] for i in sorted(pick)]
    return out


def to_scene(ep: Episode, rec) -> Scene:
    return Scene(
        velocity=tuple(rec.velocity),
        acceleration=tuple(rec.acceleration),
        yaw_rate=rec.yaw_rate,
        command=rec.command,
        frames=ep.frames[rec.context_frames],
    )


def constant_velocity(rec, steps: int = 40, dt: float = 0.1) -> np.ndarray:
    t = dt * np.arange(1, steps + 1)
    v = rec.velocity
    return np.stack([v[0] * t, v[1] * t, np.zeros_like(t)], axis=1)


def l2_at(poses: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    d = np.linalg.norm(poses[..., :2] - ref[..., :2], axis=-1)  # (S, 40)
    return {f"l2_{h}s": float(d[:, 10 * h - 1].mean()) for h in HORIZONS}


def plan_all(engine, scenes, options: PlanOptions, batch: int = 32) -> list:
    out = []
    for i in range(0, len(scenes), batch):
        out.extend(engine.plan(scenes[i : i + batch], options))
    return out


def open_loop(engine, data) -> dict:
    scenes = [to_scene(ep, rec) for ep, rec in data]
    refs = np.stack([rec.future for _, rec in data])
    t = time.time()
    plans = plan_all(engine, scenes, PlanOptions(rounds=3))
    elapsed = time.time() - t
    model = np.stack([r.samples[0].poses for r in plans])
    cv = np.stack([constant_velocity(rec) for _, rec in data])
    tok = engine.tokenizer
    log_acc = np.stack([tok.trajectory_to_accelerations(rec.future, rec.velocity) for _, rec in data])  # as labelled
    model_acc = np.stack([r.samples[0].accelerations for r in plans])
    result = {}
    scenario = np.array([ep.meta["scenario"] for ep, _ in data])
    by_scenario: dict[str, dict] = {}
    for name, poses in (("model", model), ("log", refs), ("constant_velocity", cv)):
        subs = [score(p, ScoringScene.from_record(rec)) for p, (_, rec) in zip(poses, data, strict=True)]
        pdms = np.array([s["pdms"][0] for s in subs])
        row = {k: float(np.mean([s[k][0] for s in subs])) for k in ("pdms", "nc", "dac", "ttc", "ep", "c")}
        row.update(l2_at(poses, refs))
        result[name] = row
        for sc in sorted(set(scenario)):
            sel = scenario == sc
            by_scenario.setdefault(sc, {"scenes": int(sel.sum())})[f"{name}_pdms"] = float(pdms[sel].mean())
            by_scenario[sc][f"{name}_l2_4s"] = l2_at(poses[sel], refs[sel])["l2_4s"]
    result["by_scenario"] = by_scenario
    result["model"]["ax_error"] = float(np.abs(model_acc[..., 0] - log_acc[..., 0]).mean())
    result["model"]["ay_error"] = float(np.abs(model_acc[..., 1] - log_acc[..., 1]).mean())
    result["scenes"] = len(data)
    result["plans_per_s"] = len(data) / elapsed
    return result


def scheduler_table(engine, data) -> list[dict]:
    scenes = [to_scene(ep, rec) for ep, rec in data]
    refs = np.stack([rec.future for _, rec in data])
    rows = []
    for name, rounds in SCHEDULER_TABLE:
        plans = plan_all(engine, scenes, PlanOptions(scheduler=name, rounds=rounds))
        poses = np.stack([r.samples[0].poses for r in plans])
        l2 = l2_at(poses, refs)
        pdms = np.mean(
            [score(p, ScoringScene.from_record(rec))["pdms"][0] for p, (_, rec) in zip(poses, data, strict=True)]
        )
        rows.append(
            {
                "scheduler": name,
                "rounds": rounds,
                "mean_l2": float(np.mean(list(l2.values()))),
                "pdms": float(pdms),
                "rounds_used": float(np.mean([len(r.samples[0].rounds) for r in plans])),
                **l2,
            }
        )
    return rows


# ----------------------------------------------------------------------------- closed loop


def closed_loop(
    engine, per_scenario: int, split: str = "test", policies=POLICIES, checkpoint: str | None = None, workers: int = 1
) -> dict:
    """Every policy drives the first ``per_scenario`` seeds of the split in every scenario
    (``sim.driver.drive``); with ``workers`` > 1 the episodes run in that many processes, each
    loading ``checkpoint`` once (the episodes are deterministic, so the figures are the same)."""
    seeds = split_seeds(split, per_scenario)
    jobs = [(policy, sc, seed) for policy in policies for sc in SCENARIOS for seed in seeds]
    if workers > 1:
        if checkpoint is None:
            raise ValueError("closed_loop with workers > 1 needs the checkpoint's path")
        threads = max(1, (os.cpu_count() or 2) // workers)
        with mp.get_context("spawn").Pool(workers, _init_worker, (checkpoint, threads)) as pool:
            outcomes = pool.map(_drive_job, jobs)
    else:
        outcomes = [drive(engine, sc, seed, policy) for policy, sc, seed in jobs]
    runs = dict(zip(jobs, outcomes, strict=True))
    out = {}
    for policy in policies:
        out[policy] = {
            **_closed_summary([runs[policy, sc, seed] for sc in SCENARIOS for seed in seeds]),
            "by_scenario": {sc: _closed_summary([runs[policy, sc, seed] for seed in seeds]) for sc in SCENARIOS},
            "seeds": seeds,
        }
    return out


_worker_engine = None


def _init_worker(checkpoint: str, threads: int) -> None:
    global _worker_engine
    _worker_engine = load_worker_engine(checkpoint, threads)


def _drive_job(job: tuple[str, str, int]) -> dict:
    policy, scenario, seed = job
    return drive(_worker_engine, scenario, seed, policy)


def _closed_summary(runs: list[dict]) -> dict:
    return {
        "episodes": len(runs),
        "collision_rate": float(np.mean([r["collision"] for r in runs])),
        "offroad_rate": float(np.mean([r["offroad"] for r in runs])),
        "progress_m": float(np.mean([r["progress_m"] for r in runs])),
        "mean_speed": float(np.mean([r["mean_speed"] for r in runs])),
    }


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


# ----------------------------------------------------------------------------- world model, surprise
def world_model(engine, data, out_dir: Path, n_strip: int = 3) -> dict:
    acc, psnr = [], []
    strips = []
    for i, (ep, rec) in enumerate(data):
        real = resized(ep.frames[rec.future_frames], engine.cfg)
        (r,) = engine.imagine([to_scene(ep, rec)], [Actions(trajectory=rec.future)], EditOptions(rounds=2))
        real_tokens = engine.encode_frames(real)
        acc.append(float((r.future_tokens == real_tokens).mean()))
        mse = ((r.frames.astype(float) - real.astype(float)) ** 2).mean()
        psnr.append(float(10 * np.log10(255.0**2 / max(mse, 1e-6))))
        if i < n_strip:
            strips.append(np.concatenate([np.concatenate(list(real), 1), np.concatenate(list(r.frames), 1)], 0))
    if strips:
        from PIL import Image

        Image.fromarray(np.concatenate(strips, 0)).save(out_dir / "imagined_vs_real.png")
    return {"token_accuracy": float(np.mean(acc)), "psnr_db": float(np.mean(psnr)), "scenes": len(data)}


def surprise_sweep(engine, data) -> dict:
    s_all, p_all, per_scene = [], [], []
    tok = engine.tokenizer
    for ep, rec in data:
        (r,) = engine.surprise(
            [to_scene(ep, rec)],
            [Actions(trajectory=rec.future)],
            [[LateralShift(o) for o in OFFSETS]],
            EditOptions(rounds=1),
        )
        scene = ScoringScene.from_record(rec)
        shifted = np.stack([tok.shift_laterally(rec.future, o) for o in OFFSETS])
        shifted[..., 2] = rec.future[None, :, 2]
        pdms = score(shifted, scene)["pdms"]
        s_all += list(r.overall)
        p_all += list(pdms)
        if np.ptp(pdms) > 0 and np.ptp(r.overall) > 0:
            per_scene.append(spearmanr(r.overall, pdms).statistic)
    pooled = spearmanr(s_all, p_all).statistic
    return {
        "spearman_pooled": float(pooled),
        "spearman_per_scene_mean": float(np.mean(per_scene)) if per_scene else None,
        "scenes": len(data),
        "offsets_m": list(OFFSETS),
        "surprise_when_pdms0": float(np.mean([s for s, p in zip(s_all, p_all, strict=True) if p == 0] or [np.nan])),
        "surprise_when_pdms1": float(np.mean([s for s, p in zip(s_all, p_all, strict=True) if p == 1] or [np.nan])),
    }


def loss_plot(run: Path, out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = sorted(run.glob("*.jsonl"))
    if not files:
        return
    fig, axes = plt.subplots(1, len(files), figsize=(5 * len(files), 3.5), squeeze=False)
    for ax, f in zip(axes[0], files, strict=True):
        rows = [json.loads(line) for line in f.read_text().splitlines()]
        keys = [k for k in rows[-1] if k not in ("step", "time_s", "lr", "codes_in_batch")]
        for k in keys:
            ax.plot([r["step"] for r in rows if k in r], [r[k] for r in rows if k in r], label=k)
        ax.set_title(f.stem)
        ax.set_yscale("log")
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out_dir / "loss_curves.png", dpi=90)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/default")
    ap.add_argument("--logs", default="data/logs")
    ap.add_argument("--run", default="runs/default")
    ap.add_argument("--out", default="runs/default/eval")
    ap.add_argument("--every", type=int, default=4, help="take every k-th frame of each test episode as a scene")
    ap.add_argument("--limit", type=int, default=400)
    ap.add_argument("--closed-loop-seeds", type=int, default=4, help="episodes per scenario")
    ap.add_argument(
        "--split", default="test", choices=["val", "test"], help="scenes and closed-loop seeds (val: to choose)"
    )
    ap.add_argument(
        "--skip",
        nargs="*",
        default=[],
        choices=[
            "open_loop",
            "closed_loop",
            "schedulers",
            "world",
            "surprise",
            "lane_response",
            "braking",
            "curve_speed",
        ],
    )
    ap.add_argument(
        "--policies",
        nargs="+",
        default=list(POLICIES),
        choices=POLICIES,
        help="the closed loop's (model alone: to screen)",
    )
    ap.add_argument("--workers", type=int, default=1, help="processes for the closed loop's episodes")
    args = ap.parse_args(argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    engine = load_checkpoint(args.checkpoint)
    data = test_scenes(engine, args.logs, args.split, args.every, args.limit)
    report: dict = {"checkpoint": engine.checkpoint_id, "split": args.split, "scenes": len(data)}
    t = time.time()
    if "open_loop" not in args.skip:
        report["open_loop"] = open_loop(engine, data)
        _print_open_loop(report["open_loop"], args.split)
    if "schedulers" not in args.skip:
        spread = np.unique(np.linspace(0, len(data) - 1, min(len(data), 200)).round().astype(int))
        report["schedulers"] = scheduler_table(engine, [data[i] for i in spread])  # every scenario
        _print_rows("scheduler table", report["schedulers"], ["scheduler", "rounds", "mean_l2", "pdms", "rounds_used"])
    small = data[:: max(1, len(data) // 40)][:40]
    if "world" not in args.skip:
        report["world_model"] = world_model(engine, small, out_dir)
        print("world model:", report["world_model"])
    if "surprise" not in args.skip:
        report["surprise"] = surprise_sweep(engine, small)
        print("surprise:", report["surprise"])
    if "lane_response" not in args.skip:
        report["lane_response"] = lane_response(engine, split_seeds(args.split, args.closed_loop_seeds))
        _print_rows(
            "lane response (the sideways position at 2 s, m, left positive)",
            [{"case": k, **v} for k, v in report["lane_response"]["by_case"].items()],
            ["case", "label_y2", "model_y2"],
        )
        print({k: v for k, v in report["lane_response"].items() if k != "by_case"})
    if "braking" not in args.skip:
        report["braking"] = braking_response(engine, args.logs, args.split)
        print("braking response:", {k: v for k, v in report["braking"].items() if k != "by_scenario"})
    if "curve_speed" not in args.skip:
        report["curve_speed"] = curve_speed_response(engine, data)
        print("curve speed response:", {k: v for k, v in report["curve_speed"].items() if k != "by_scenario"})
    if "closed_loop" not in args.skip:
        report["closed_loop"] = closed_loop(
            engine, args.closed_loop_seeds, args.split, args.policies, args.checkpoint, args.workers
        )
        cols = ["episodes", "collision_rate", "offroad_rate", "progress_m", "mean_speed"]
        _print_rows("closed loop", [{"policy": k, **v} for k, v in report["closed_loop"].items()], ["policy", *cols])
        _print_rows(
            "closed loop by scenario",
            [
                {"policy": k, "scenario": sc, **r}
                for k, v in report["closed_loop"].items()
                for sc, r in v["by_scenario"].items()
            ],
            ["policy", "scenario", *cols],
        )
    report["seconds"] = time.time() - t
    loss_plot(Path(args.run), out_dir)
    (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {out_dir / 'report.json'}")


def _print_open_loop(r: dict, split: str) -> None:
    _print_rows(
        f"open loop ({r['scenes']} {split} scenes)",
        [{"method": k, **v} for k, v in r.items() if k != "by_scenario" and isinstance(v, dict)],
        ["method", "l2_1s", "l2_2s", "l2_3s", "l2_4s", "pdms", "nc", "dac", "ttc", "ep", "c"],
    )
    _print_rows(
        "open loop by scenario",
        [{"scenario": k, **v} for k, v in r["by_scenario"].items()],
        ["scenario", "scenes", "model_pdms", "log_pdms", "constant_velocity_pdms", "model_l2_4s"],
    )


def _print_rows(title: str, rows: list[dict], cols: list[str]) -> None:
    print(f"\n{title}")
    print("  ".join(f"{c:>18}" for c in cols))
    for r in rows:
        print("  ".join(f"{r[c]:>18.3f}" if isinstance(r.get(c), float) else f"{r.get(c)!s:>18}" for c in cols))


if __name__ == "__main__":
    main()
