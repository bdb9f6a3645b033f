"""Write the default checkpoint with its model card (data, commands, seeds, training time and every
evaluation figure) into config.json, and the same card as Markdown beside it.

    python -m training.card --run runs/default --logs data/logs --out checkpoints/default
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .train import export

_MIX = "--mix 0.5 0.2 0.1 0.2 --full-noise 0.5"
COMMANDS = [  # the recipe from nothing, as ``make data train evaluate`` runs it
    "python -m training.collect --out data/logs --episodes 80",
    "python -m training.collect --out data/logs --episodes 20 --first-seed 80 --perturb",
    "python -m training.collect --out data/logs --episodes 20 --first-seed 100 --perturb --push-scale 0.3",
    "python -m training.offsets --out data/offsets --episodes 24 --first-seed 400 --every 1.0",
    "python -m training.collect --out data/leadbrake --episodes 48 --first-seed 600 --lead-brake --headway 0.6 1.5 "
    "--scenarios highway-sparse highway-dense highway-3lane merge",
    "python -m training.collect --out data/speeds --episodes 48 --first-seed 700 --speed-range 3.5 8.5 "
    "--scenarios roundabout",
    "python -m training.collect --out data/speeds --episodes 48 --first-seed 700 --speed-range 3.5 7.5 "
    "--scenarios racetrack",
    "python -m training.vq --logs data/logs --run runs/default --steps 1500 --batch 16",
    "python -m training.dataset --logs data/logs data/offsets data/leadbrake data/speeds --run runs/default",
    "python -m training.train --run runs/default --stage 1 --steps 300 3000 1500 --mix 1 0 0 0",
    "mkdir -p runs/default/logs-only && ln -sf ../scenes_train.npz ../stage1.safetensors ../vq.safetensors "
    "runs/default/logs-only/",
    "python -m training.train --run runs/default/logs-only --stage 2 --steps 300 3000 1500 --mix 1 0 0 0",
    "python -m training.train --run runs/default --stage 2 --steps 300 3000 1500 "
    f"--init runs/default/logs-only/stage2.safetensors {_MIX}",
    f"python -m training.train --run runs/default --stage 3 --steps 300 3000 1500 {_MIX} --out runs/default/checkpoint",
    "python -m training.evaluate --checkpoint runs/default/checkpoint --logs data/logs --run runs/default "
    "--out runs/default/eval",
    "python -m training.card --run runs/default --logs data/logs data/offsets data/leadbrake data/speeds "
    "--out checkpoints/default",
]


def describe_logs(*roots: Path) -> str:
    """What the logs hold: episodes per scenario and split, seeds, the pushed (recovery) ones, the
    ones with a braking lead car, a drawn speed or a drawn time gap, the DAgger forks, the lane-offset
    logs."""
    metas = []
    for path in sorted(p for logs in roots for p in logs.glob("*/*.npz")):
        with np.load(path, allow_pickle=False) as z:
            metas.append(json.loads(str(z["meta"])))
    forks = [m for m in metas if "dagger" in m]
    offsets = [m for m in metas if "offset" in m]
    lead = [m for m in metas if m.get("lead_brakes") is not None]
    speeds = [m for m in metas if m.get("drawn_speed") is not None and m.get("lead_brakes") is None]
    # logs before ``headway_drawn`` was recorded drew their gap only together with lead brakes
    gaps = [
        m for m in metas if m.get("headway_drawn") and m.get("lead_brakes") is None and m.get("drawn_speed") is None
    ]
    drawn = {id(m) for m in lead + speeds + gaps}
    metas = [m for m in metas if "dagger" not in m and "offset" not in m and id(m) not in drawn]
    if not metas:
        return "no logs found"
    first = metas[0]
    scenarios = sorted({m["scenario"] for m in metas})
    clean = [m["seed"] for m in metas if not m.get("perturbed")]
    pushed = [m["seed"] for m in metas if m.get("perturbed")]
    scales: dict[float, list[int]] = {}
    for m in metas:
        if m.get("perturbed"):
            scales.setdefault(m.get("push_scale") or 1.0, []).append(m["seed"])
    splits = {s: sum(m["split"] == s for m in metas) for s in ("train", "val", "test")}
    text = (
        f"highway-env logs driven by the IDM + MOBIL expert in {len(scenarios)} scenarios ({', '.join(scenarios)}): "
        f"{len(metas)} episodes, clean driving on seeds {min(clean)}-{max(clean)}"
    )
    if pushed:
        text += (
            ", recovery driving (the expert pushed off and recovering, no push in any training future) "
            "on seeds "
            + ", ".join(f"{min(v)}-{max(v)} (pushes x{k:g})" for k, v in sorted(scales.items(), key=lambda kv: -kv[0]))
        )
    if lead:
        headways = [m["headway_s"] for m in lead]
        text += (
            f"; braking lead cars: {len(lead)} episodes ({_seeds_and_scenarios(lead)}; "
            f"{sum(len(m['lead_brakes']) for m in lead)} brakes of the car ahead, the expert's time gap "
            f"{min(headways):.2f}-{max(headways):.2f} s)"
        )
    if speeds:
        drawn_speeds = [m["drawn_speed"] for m in speeds]
        text += (
            f"; drawn speeds: {len(speeds)} episodes ({_seeds_and_scenarios(speeds)}; the expert at "
            f"{min(drawn_speeds):.1f}-{max(drawn_speeds):.1f} m/s)"
        )
    if gaps:
        headways = [m["headway_s"] for m in gaps]
        text += (
            f"; drawn time gaps: {len(gaps)} episodes ({_seeds_and_scenarios(gaps)}; the expert's time gap "
            f"{min(headways):.2f}-{max(headways):.2f} s)"
        )
    if forks:
        seeds = sorted({m["seed"] for m in forks})
        models = sorted({m["dagger"]["checkpoint"] for m in forks})
        text += (
            f"; DAgger: {len(forks)} forks (the expert taking over from a state the model drove into, its 4 s "
            f"the label) from the driving of model {', '.join(models)} on training seeds {seeds[0]}-{seeds[-1]} "
            f"({len(seeds)} seeds x {len({m['scenario'] for m in forks})} scenarios)"
        )
    if offsets:
        seeds = sorted({m["seed"] for m in offsets})
        text += (
            f"; lane offsets: {len(offsets)} logs (the car carried 1 s off its lane's centre and direction, the "
            f"keep-lane expert's way back its label) from the expert's driving on training seeds "
            f"{seeds[0]}-{seeds[-1]} ({len(seeds)} seeds x {len({m['scenario'] for m in offsets})} scenarios)"
        )
    return text + (
        f"; split by seed (0 mod 10 test, 1 mod 10 val): {splits}; evaluation on clean test episodes only; "
        f"camera: bird's-eye render rotated to the ego, {first['image'][0]}x{first['image'][1]}, "
        f"{first['camera_px_per_m']:g} px/m, 2 Hz"
    )


def _seeds_and_scenarios(metas: list[dict]) -> str:
    seeds = sorted({m["seed"] for m in metas})
    return f"seeds {seeds[0]}-{seeds[-1]}, {', '.join(sorted({m['scenario'] for m in metas}))}"


def build_card(run: Path, logs: list[Path], commands: list[str]) -> dict:
    read = lambda name: json.loads((run / name).read_text()) if (run / name).exists() else None  # noqa: E731
    train = read("train_report.json") or {}
    return {
        "name": "discrete-wam-tiny",
        "trained": True,
        "data": describe_logs(*logs),
        "commands": commands,
        "seeds": {"collection": "episode seed", "training": 0},
        "training_seconds": {
            k: round(v["seconds"]) for k, v in train.items() if isinstance(v, dict) and "seconds" in v
        },
        "training_steps": {k: v["steps"] for k, v in train.items() if isinstance(v, dict) and "steps" in v},
        "vq_eval": read("vq_eval.json"),
        "evaluation": read("eval/report.json"),
    }


def markdown(card: dict) -> str:
    lines = [f"# {card['name']}", "", card["data"], "", "## Commands", ""]
    lines += [f"    {c}" for c in card["commands"]]
    lines += ["", "## Training", "", f"steps {card['training_steps']}, seconds {card['training_seconds']}", ""]
    ev = card.get("evaluation") or {}
    if ev.get("open_loop"):
        lines += [
            "## Open loop (test split)",
            "",
            "| method | L2 1 s | L2 2 s | L2 3 s | L2 4 s | PDMS |",
            "|---|---|---|---|---|---|",
        ]
        for name in ("model", "log", "constant_velocity"):
            r = ev["open_loop"][name]
            lines.append(
                f"| {name} | {r['l2_1s']:.2f} | {r['l2_2s']:.2f} | {r['l2_3s']:.2f} | {r['l2_4s']:.2f} | "
                f"{r['pdms']:.3f} |"
            )
    if ev.get("open_loop", {}).get("by_scenario"):
        lines += [
            "",
            "By scenario (PDMS; L2 at 4 s of the model's plans):",
            "",
            "| scenario | scenes | model | log | constant velocity | model L2 4 s |",
            "|---|---|---|---|---|---|",
        ]
        for sc, r in ev["open_loop"]["by_scenario"].items():
            lines.append(
                f"| {sc} | {r['scenes']} | {r['model_pdms']:.3f} | {r['log_pdms']:.3f} | "
                f"{r['constant_velocity_pdms']:.3f} | {r['model_l2_4s']:.2f} |"
            )
    if ev.get("schedulers"):
        lines += ["", "## Schedulers", "", "| scheduler | rounds | mean L2 | PDMS |", "|---|---|---|---|"]
        lines += [
            f"| {r['scheduler']} | {r['rounds']} | {r['mean_l2']:.3f} | {r['pdms']:.3f} |" for r in ev["schedulers"]
        ]
    if ev.get("closed_loop"):
        lines += [
            "",
            "## Closed loop",
            "",
            "| policy | collisions | off-road | progress m | mean speed |",
            "|---|---|---|---|---|",
        ]
        for k, r in ev["closed_loop"].items():
            lines.append(
                f"| {k} | {r['collision_rate']:.2f} | {r['offroad_rate']:.2f} | {r['progress_m']:.0f} | "
                f"{r['mean_speed']:.1f} |"
            )
        by = {k: r["by_scenario"] for k, r in ev["closed_loop"].items() if "by_scenario" in r}
        if by:
            policies = list(by)
            lines += [
                "",
                "By scenario (collisions / off-road, share of episodes):",
                "",
                "| scenario | " + " | ".join(policies) + " |",
                "|---|" + "---|" * len(policies),
            ]
            for sc in by[policies[0]]:
                cells = [f"{by[k][sc]['collision_rate']:.2f} / {by[k][sc]['offroad_rate']:.2f}" for k in policies]
                lines.append(f"| {sc} | " + " | ".join(cells) + " |")
    for key in ("world_model", "surprise", "lane_response", "braking", "curve_speed"):
        if ev.get(key):
            lines += ["", f"## {key.replace('_', ' ')}", "", "```", json.dumps(ev[key], indent=1), "```"]
    if card.get("shortfalls"):
        lines += ["", "## Where it falls short", ""] + [f"- {s}" for s in card["shortfalls"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", default="runs/default")
    ap.add_argument("--out", default="checkpoints/default")
    ap.add_argument("--logs", nargs="+", default=["data/logs"], help="the log roots the model was trained on")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--commands", default=None, help="JSON list of the commands as run (default: the recipe)")
    ap.add_argument("--shortfalls", default=None, help="JSON list of sentences for the card")
    args = ap.parse_args(argv)
    from model_core import ModelConfig

    run = Path(args.run)
    commands = json.loads(Path(args.commands).read_text()) if args.commands else COMMANDS
    card = build_card(run, [Path(x) for x in args.logs], commands)
    if args.shortfalls:
        card["shortfalls"] = json.loads(Path(args.shortfalls).read_text())
    export(ModelConfig.from_name(args.preset), run, Path(args.out), card)
    (Path(args.out).parent / "MODEL_CARD.md").write_text(markdown(card))
    print(f"wrote {args.out} and {Path(args.out).parent / 'MODEL_CARD.md'}")


if __name__ == "__main__":
    main()
