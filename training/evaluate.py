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
  accuracy and PSNR, a PNG strip, and per horizon the other cars found in them, matched one to
  one with the real ones (recall, precision, centre error, the ego's own error; ``world_metrics``)
  beside the last context frame repeated and the VQ round trip of the real frame;
- surprise: lateral counterfactual sweeps of held-out scenes scored by PDMS and by surprise: the
  Spearman correlation between them, and the AUROC of unsafe against safe counterfactuals,
  pooled and per scenario, beside the counterfactual's distance from the factual path;
- lane response: the car set off its lane's centre or direction on the highways, the model's
  plans against the keep-lane expert's way back (slope 1 is the expert's answer, 0 none);
- braking response: the plans' mean acceleration against the log's where the log brakes;
- curve speed: the scenes in curves planned again with 70% of the car's velocity in the ego state
  (frames as they are), the plans' curvature against the one at its speed (1: the same path,
  slower; 2: the same sideways acceleration);
- decisions: 40 scenes planned under each of their top-16 decisions forced, the plans' spread and
  following error at 4 s against what those decisions ask for (``probes.decision_following``).
Everything goes through the engine's public calls, pixels through the checkpoint's tokenizer.
To screen checkpoints closed loop: ``--split val --skip open_loop schedulers world surprise lane_response
braking curve_speed decisions --policies model --closed-loop-seeds 20``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from model_core import Actions, EditOptions, PlanOptions, load_checkpoint

from .closed_loop import closed_loop
from .configs import EvaluateConfig, RiskConfig, add_flags, from_flags
from .eval_scenes import plan_all, test_scenes, to_scene
from .log_format import split_seeds
from .probes import braking_response, curve_speed_response, decision_following, lane_response
from .risk import OFFSETS, counterfactual_rows, risk_report, spread
from .scoring import ScoringScene, score
from .sim.driver import POLICIES, resized
from .world_metrics import frame_metrics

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
SURPRISE_SCENES = 160  # the surprise section's scenes, spread over the split's episodes (``risk.spread``)
SECTIONS = (
    "open_loop",
    "closed_loop",
    "schedulers",
    "world",
    "surprise",
    "lane_response",
    "braking",
    "curve_speed",
    "decisions",
)
# the sections that read the logs' scenes of the split
LOGGED_SECTIONS = ("open_loop", "schedulers", "world", "surprise", "braking", "curve_speed", "decisions")
WORLD_ROWS = ("model", "copy_last", "vq_round_trip")  # the imagined frames and their two yardsticks


def constant_velocity(rec, steps: int = 40, dt: float = 0.1) -> np.ndarray:
    t = dt * np.arange(1, steps + 1)
    v = rec.velocity
    return np.stack([v[0] * t, v[1] * t, np.zeros_like(t)], axis=1)


def l2_at(poses: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    d = np.linalg.norm(poses[..., :2] - ref[..., :2], axis=-1)  # (S, 40)
    return {f"l2_{h}s": float(d[:, 10 * h - 1].mean()) for h in HORIZONS}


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


# ----------------------------------------------------------------------------- world model, surprise
def world_model(engine, data, out_dir: Path, n_strip: int = 3) -> dict:
    """Imagined futures under the log's own actions against the frames the camera saw: token
    accuracy, PSNR, and per horizon the cars in them (``world_metrics``) beside the last context
    frame repeated and the real future through the tokenizer and back."""
    cfg = engine.cfg
    acc, psnr = [], []
    strips = []
    pairs: dict[str, list[list]] = {k: [[] for _ in range(cfg.n_future_frames)] for k in WORLD_ROWS}
    for i, (ep, rec) in enumerate(data):
        real = resized(ep.frames[rec.future_frames], cfg)
        last = resized(ep.frames[rec.context_frames[-1:]], cfg)[0]
        (r,) = engine.imagine([to_scene(ep, rec)], [Actions(trajectory=rec.future)], EditOptions(rounds=2))
        real_tokens = engine.encode_frames(real)
        round_trip = engine.decode_frames(real_tokens)
        for h in range(cfg.n_future_frames):
            for k, frame in zip(WORLD_ROWS, (r.frames[h], last, round_trip[h]), strict=True):
                pairs[k][h].append((real[h], frame))
        acc.append(float((r.future_tokens == real_tokens).mean()))
        mse = ((r.frames.astype(float) - real.astype(float)) ** 2).mean()
        psnr.append(float(10 * np.log10(255.0**2 / max(mse, 1e-6))))
        if i < n_strip:
            strips.append(np.concatenate([np.concatenate(list(real), 1), np.concatenate(list(r.frames), 1)], 0))
    if strips:
        from PIL import Image

        Image.fromarray(np.concatenate(strips, 0)).save(out_dir / "imagined_vs_real.png")
    objects = [
        {"horizon_s": (h + 1) * cfg.future_frame_interval_s, **{k: frame_metrics(pairs[k][h], cfg) for k in WORLD_ROWS}}
        for h in range(cfg.n_future_frames)
    ]
    return {
        "token_accuracy": float(np.mean(acc)),
        "psnr_db": float(np.mean(psnr)),
        "scenes": len(data),
        "objects": objects,
    }


def surprise_sweep(engine, data) -> dict:
    """Counterfactuals of the scenes (``risk.counterfactual_rows``: the log's future shifted
    sideways, and trajectories of the decision vocabulary): surprise against PDMS over each scene's
    lateral sweep (Spearman), and unsafe against safe by the scorer against the true future
    (``risk.risk_report``: the AUROC of the risk where the checkpoint gives one, of surprise and of
    the plain distance from the factual path, pooled and per scenario; the risk's calibration),
    over every counterfactual and over the lateral sweeps alone."""
    rows = counterfactual_rows(engine, data, RiskConfig.decisions)
    lateral = [r for r in rows if r["kind"] == "lateral_offset"]
    per_scene = []
    for n in sorted({r["scene"] for r in lateral}):
        s, p = zip(*((r["surprise"], r["pdms"]) for r in lateral if r["scene"] == n), strict=True)
        if np.ptp(p) > 0 and np.ptp(s) > 0:
            per_scene.append(spearmanr(s, p).statistic)
    s_all, p_all = [r["surprise"] for r in lateral], [r["pdms"] for r in lateral]
    return {
        "spearman_pooled": float(spearmanr(s_all, p_all).statistic),
        "spearman_per_scene_mean": float(np.mean(per_scene)) if per_scene else None,
        "scenes": len(data),
        "offsets_m": list(OFFSETS),
        "decisions_per_scene": RiskConfig.decisions,
        "surprise_when_pdms0": float(np.mean([s for s, p in zip(s_all, p_all, strict=True) if p == 0] or [np.nan])),
        "surprise_when_pdms1": float(np.mean([s for s, p in zip(s_all, p_all, strict=True) if p == 1] or [np.nan])),
        "unsafe_vs_safe": risk_report(rows),
        "unsafe_vs_safe_lateral": risk_report(lateral),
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
    choices = {"split": ["val", "test"], "skip": list(SECTIONS), "policies": list(POLICIES)}
    add_flags(ap, EvaluateConfig, choices)
    args = from_flags(EvaluateConfig, ap.parse_args(argv))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    engine = load_checkpoint(args.checkpoint)
    data = test_scenes(engine, args.logs, args.split, args.every, args.limit)
    if not data and (need := [s for s in LOGGED_SECTIONS if s not in args.skip]):
        ap.error(f"no {args.split} scenes under {args.logs}: the sections {need} need them (or --skip them)")
    report: dict = {"checkpoint": engine.checkpoint_id, "split": args.split, "scenes": len(data)}
    t = time.time()
    if "open_loop" not in args.skip:
        report["open_loop"] = open_loop(engine, data)
        _print_open_loop(report["open_loop"], args.split)
    if "schedulers" not in args.skip:
        report["schedulers"] = scheduler_table(engine, spread(data, 200))  # every scenario
        _print_rows("scheduler table", report["schedulers"], ["scheduler", "rounds", "mean_l2", "pdms", "rounds_used"])
    small = data[:: max(1, len(data) // 40)][:40]
    if "world" not in args.skip:
        report["world_model"] = world_model(engine, small, out_dir)
        print("world model:", report["world_model"])
    if "surprise" not in args.skip:
        report["surprise"] = surprise_sweep(engine, spread(data, SURPRISE_SCENES))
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
    if "decisions" not in args.skip:
        report["decisions"] = decision_following(engine, [to_scene(ep, rec) for ep, rec in small])
        print("decision following:", report["decisions"])
    if "closed_loop" not in args.skip:
        report["closed_loop"] = closed_loop(
            engine, args.closed_loop_seeds, args.split, args.policies or list(POLICIES), args.checkpoint, args.workers
        )
        cols = ["episodes", "collision_rate", "offroad_rate", "failure_rate", "progress_m", "mean_speed"]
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
