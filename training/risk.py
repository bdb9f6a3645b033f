"""A counterfactual's risk (``model_core.risk``) calibrated on the validation split: the
probability that its trajectory is unsafe within the 4 s, for a service that thresholds it.

    python -m training.risk --checkpoint runs/scene/checkpoint --logs data/logs --out runs/risk/checkpoint

The counterfactuals (``counterfactual_rows``): in each of ``scenes`` scenes of the split's logs
(spread over its episodes), the log's own future shifted sideways by each of ``OFFSETS`` and
``decisions`` trajectories of the decision vocabulary drawn per scene (seeded), each asked of the
engine's ``surprise`` against the log's own actions. Each is labelled by the project's scorer
against the true future: unsafe where NC or DAC is 0, safe where PDMS is at least ``SAFE_PDMS``.
The weights of ``RISK_FEATURES`` and the bias are fitted by logistic regression (L-BFGS, a small
L2 penalty) on every counterfactual of the validation split, unsafe against not unsafe, and
written into the checkpoint (``ModelConfig.risk_weights``); its card gets the validation report
(``risk_report``): the AUROC of unsafe against safe for the risk, the surprise and the distance
from the factual path, pooled and per scenario, and the risk's expected calibration error with its
reliability table. ``training.evaluate``'s surprise section reports the same on the test split.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from model_core import Actions, EditOptions, LateralShift, load_checkpoint, save_checkpoint
from model_core.config import RISK_FEATURES
from model_core.risk import risk, risk_features
from model_core.scene_head import Judgement

from .configs import RiskConfig, add_flags, from_flags
from .eval_scenes import test_scenes, to_scene
from .scoring import ScoringScene, score
from .world_metrics import auroc

OFFSETS = (-6.0, -4.0, -2.0, -1.0, 0.0, 1.0, 2.0, 4.0, 6.0)  # m, the log's future shifted sideways
SAFE_PDMS = 0.8  # a counterfactual at least this good by the scorer is safe (unsafe: NC or DAC 0)
CALIBRATION_BINS = 10  # equal-width bins of the reliability table and the expected calibration error
L2_PENALTY = 1e-3  # on the weights (not the bias), per counterfactual


def spread(data: list, n: int) -> list:
    """At most ``n`` of ``data``, evenly spread (every episode and scenario of a split)."""
    pick = np.unique(np.linspace(0, len(data) - 1, min(len(data), n)).round().astype(int))
    return [data[i] for i in pick] if data else []


def counterfactual_rows(engine, data: list, decisions: int, seed: int = 0) -> list[dict]:
    """Per counterfactual of each scene (the module's docstring): its scenario, scene, kind,
    surprise, distance from the factual path (m, mean over the 4 s), the scorer's NC, DAC and PDMS,
    unsafe, and where the engine gives them its scene check (``SurpriseResult.scene``) and risk."""
    rng = np.random.default_rng(seed)
    tok, out = engine.tokenizer, []
    for n, (ep, rec) in enumerate(data):
        speed = float(np.hypot(*rec.velocity))
        vocab = engine.decisions.trajectories(speed)
        drawn = vocab[np.sort(rng.choice(len(vocab), min(decisions, len(vocab)), replace=False))]
        (r,) = engine.surprise(
            [to_scene(ep, rec)],
            [Actions(trajectory=rec.future)],
            [[LateralShift(o) for o in OFFSETS] + [Actions(trajectory=t) for t in drawn]],
            EditOptions(rounds=1),
        )
        shifted = np.stack([tok.shift_laterally(rec.future, o) for o in OFFSETS])
        shifted[..., 2] = rec.future[None, :, 2]
        trajectories = np.concatenate([shifted, drawn]) if len(drawn) else shifted
        sub = score(trajectories, ScoringScene.from_record(rec))
        distance = np.linalg.norm(trajectories[..., :2] - rec.future[None, :, :2], axis=-1).mean(-1)
        for k in range(len(trajectories)):
            row = {
                "scenario": ep.meta["scenario"],
                "scene": n,
                "kind": "lateral_offset" if k < len(OFFSETS) else "decision",
                "surprise": float(r.overall[k]),
                "distance_m": float(distance[k]),
                **{key: float(sub[key][k]) for key in ("nc", "dac", "pdms")},
                "unsafe": bool(sub["nc"][k] == 0 or sub["dac"][k] == 0),
            }
            if r.scene is not None:
                row["scene_check"] = {key: float(v[k]) for key, v in r.scene.items()}
                row["conditioned_distance_m"] = float(r.distance_m[k])  # of the trajectory conditioned on
            if r.risk is not None:
                row["risk"] = float(r.risk[k])
            out.append(row)
    return out


def features(rows: list[dict]) -> torch.Tensor:
    """(rows, len(RISK_FEATURES)) of rows with a scene check (``risk.risk_features``)."""
    j = Judgement(*(torch.tensor([[r["scene_check"][f.name] for r in rows]]) for f in dataclasses.fields(Judgement)))
    distance = torch.tensor([r["conditioned_distance_m"] for r in rows])
    return risk_features(j, torch.tensor([r["surprise"] for r in rows]), distance)


def fit_weights(x: torch.Tensor, unsafe: torch.Tensor) -> tuple[float, ...]:
    """Logistic regression of ``unsafe`` on ``x`` (rows, features): the weights, then the bias."""
    w = torch.zeros(x.shape[1] + 1, dtype=torch.float64, requires_grad=True)
    x, y = x.double(), unsafe.double()
    opt = torch.optim.LBFGS([w], max_iter=500, tolerance_grad=1e-10, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        z = x @ w[:-1] + w[-1]
        loss = torch.nn.functional.binary_cross_entropy_with_logits(z, y) + L2_PENALTY * w[:-1].square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    return tuple(float(v) for v in w.detach())


def calibration(p: np.ndarray, unsafe: np.ndarray, bins: int = CALIBRATION_BINS) -> dict:
    """The expected calibration error (the bins' |mean risk - unsafe share| weighted by their
    counts) and the reliability table (per non-empty bin: its range, count, mean risk, unsafe share)."""
    p, u = np.asarray(p, dtype=np.float64), np.asarray(unsafe, dtype=bool)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    table, ece = [], 0.0
    for b in range(bins):
        m = which == b
        if not m.any():
            continue
        mean, share = float(p[m].mean()), float(u[m].mean())
        ece += m.sum() / len(p) * abs(mean - share)
        table.append(
            {"bin": [float(edges[b]), float(edges[b + 1])], "count": int(m.sum()), "risk": mean, "unsafe": share}
        )
    return {"ece": float(ece), "reliability": table}


def risk_report(rows: list[dict]) -> dict:
    """Unsafe against safe (PDMS at least ``SAFE_PDMS``): the AUROC of the surprise, the distance
    baseline and the risk where rows carry one, pooled and per scenario; the risk's calibration
    over every row (``calibration``)."""

    def aurocs(items: list[dict]) -> dict:
        judged = [r for r in items if r["unsafe"] or r["pdms"] >= SAFE_PDMS]
        u = [r["unsafe"] for r in judged]
        out = {"unsafe": int(sum(u)), "safe": len(u) - int(sum(u))}
        for key in ("surprise", "distance_m", "risk"):
            if judged and key in judged[0]:
                out[key] = auroc([r[key] for r in judged], u)
        return out

    report = {"counterfactuals": len(rows), **aurocs(rows)}
    report["by_scenario"] = {
        sc: aurocs([r for r in rows if r["scenario"] == sc]) for sc in sorted({r["scenario"] for r in rows})
    }
    if rows and "risk" in rows[0]:
        report["calibration"] = calibration(np.array([r["risk"] for r in rows]), np.array([r["unsafe"] for r in rows]))
    return report


def fit(args: RiskConfig) -> None:
    torch.manual_seed(0)
    engine = load_checkpoint(args.checkpoint)
    if engine.model.scene_head is None:
        raise SystemExit(f"{args.checkpoint} has no scene head (ModelConfig.decision_scene_head): nothing to calibrate")
    data = spread(test_scenes(engine, args.logs, "val", args.every, None), args.scenes)
    if not data:
        raise SystemExit(f"no val scenes under {args.logs}")
    rows = counterfactual_rows(engine, data, args.decisions)
    x, unsafe = features(rows), torch.tensor([r["unsafe"] for r in rows])
    weights = fit_weights(x, unsafe)
    p = risk(weights, x).numpy()
    for r, v in zip(rows, p, strict=True):
        r["risk"] = float(v)
    report = {
        "features": list(RISK_FEATURES),
        "weights": list(weights),
        "scenes": len(data),
        "decisions_per_scene": args.decisions,
        "offsets_m": list(OFFSETS),
        "val": risk_report(rows),
    }
    print(json.dumps({k: v for k, v in report["val"].items() if k != "by_scenario"}), flush=True)
    model = engine.model
    model.cfg = dataclasses.replace(engine.cfg, risk_weights=weights)
    save_checkpoint(model, args.out, dtype=torch.bfloat16, card={**engine.card, "risk": report})
    run = Path(args.out).parent
    (run / "risk.json").write_text(json.dumps(report, indent=1))
    (run / "risk-val-rows.json").write_text(json.dumps(rows))
    print(f"wrote {args.out}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(ap, RiskConfig)
    fit(from_flags(RiskConfig, ap.parse_args(argv)))


if __name__ == "__main__":
    main()
