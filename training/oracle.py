"""The oracle closed loop: the yardstick of a decision vocabulary and of a scorer.

    python -m training.oracle --split val --seeds 20 --vocabulary arcs-8m --by rank --workers 2 \\
        --out runs/oracle/val.json

Every scenario's first ``--seeds`` seeds of the split, driven by ``sim.driver.OraclePlans``: at
each replan the best decision of the vocabulary by the scorer against the other cars' privileged
next 4 s (``sim.oracle``), its coarse trajectory followed by the model's controller. Collisions,
off-road, either (failure), progress and mean speed per scenario, as ``training.evaluate``'s
closed loop reports them; with ``--expert`` the expert's own drive of the same episodes beside it.
No model is loaded: the vocabulary is a ``model_core.config.PATH_SETS`` name or a JSON file of
curvature profiles (``training.vocabulary``).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from pathlib import Path

from model_core import ModelConfig
from model_core.config import PATH_SETS
from model_core.decisions import DecisionVocabulary

from .closed_loop import closed_summary
from .configs import OracleConfig, add_flags, from_flags
from .log_format import SPLITS, split_seeds
from .sim.driver import OraclePlans, drive
from .sim.env import SCENARIOS
from .sim.oracle import OracleChoice


def vocabulary(cfg: ModelConfig, name: str) -> DecisionVocabulary:
    """A ``PATH_SETS`` name, or a JSON file with ``path_profiles`` (``training.vocabulary``)."""
    if name in PATH_SETS:
        return DecisionVocabulary(cfg, name)
    return DecisionVocabulary(cfg, json.loads(Path(name).read_text())["path_profiles"])


def oracle_episode(job: tuple) -> dict:
    """One episode: (preset, vocabulary, by, scenario, seed, policy) -> ``drive``'s outcome, and
    for the oracle the share of its replans where no decision scored above 0."""
    preset, vocab_name, by, scenario, seed, policy = job
    cfg = ModelConfig.from_name(preset)
    if policy == "expert":
        return drive(None, scenario, seed, "expert", cfg=cfg)
    choice = OracleChoice(vocabulary(cfg, vocab_name), by)

    def make(env, route):
        return OraclePlans(env, route, env.unwrapped.vehicle.target_speed, choice)

    out = drive(None, scenario, seed, "oracle", make_driver=make, cfg=cfg)
    return {**out, "none_above_zero": sum(h["all_zero"] for h in choice.history) / max(1, len(choice.history))}


def run(preset: str, vocab_name: str, by: str, split: str, n: int, workers: int, expert: bool) -> dict:
    seeds = split_seeds(split, n)
    policies = ["oracle", "expert"] if expert else ["oracle"]
    jobs = [(preset, vocab_name, by, sc, seed, p) for p in policies for sc in SCENARIOS for seed in seeds]
    if workers > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            outcomes = pool.map(oracle_episode, jobs)
    else:
        outcomes = [oracle_episode(j) for j in jobs]
    runs = {(j[5], j[3], j[4]): o for j, o in zip(jobs, outcomes, strict=True)}
    return {
        "vocabulary": vocab_name,
        "by": by,
        "split": split,
        "seeds": seeds,
        **{
            p: {
                **closed_summary([runs[p, sc, s] for sc in SCENARIOS for s in seeds]),
                "by_scenario": {sc: closed_summary([runs[p, sc, s] for s in seeds]) for sc in SCENARIOS},
                "per_episode": {sc: [runs[p, sc, s] for s in seeds] for sc in SCENARIOS},
            }
            for p in policies
        },
    }


def table(report: dict) -> str:
    """The report as a markdown table: collisions / off-road, mean speed per scenario and overall."""
    policies = [p for p in ("oracle", "expert") if p in report]
    head = "| policy | " + " | ".join(SCENARIOS) + " | all |"
    rows = [head, "|" + " --- |" * (len(SCENARIOS) + 2)]
    for p in policies:
        cells = [report[p]["by_scenario"][sc] for sc in SCENARIOS] + [report[p]]
        rows.append(
            f"| {p} | "
            + " | ".join(f"{c['collision_rate']:.0%} / {c['offroad_rate']:.0%}, {c['mean_speed']:.1f}" for c in cells)
            + " |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(ap, OracleConfig, {"split": list(SPLITS), "by": ["rank", "pdms"]})
    args = from_flags(OracleConfig, ap.parse_args(argv))
    report = run(args.preset, args.vocabulary, args.by, args.split, args.seeds, args.workers, args.expert)
    print(f"oracle, {args.vocabulary} by {args.by}, {args.split} split, {args.seeds} seeds per scenario")
    print("(collisions / off-road, mean speed m/s)")
    print(table(report))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
