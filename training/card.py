"""Write a checkpoint with its model card (data, commands, seeds, training time and every evaluation
figure) into config.json, and the same card as Markdown in it (``MODEL_CARD.md``): from a training
run, or from a post-training run on top of its initial model's card.

    python -m training.card --run runs/default --logs data/logs --out checkpoints/stage3
    python -m training.card --post-trained runs/grpo --base checkpoints/stage3 --out checkpoints/default
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model_core.checkpoint import copy_with_card, read_config

from . import recipe
from .train import export

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RECIPE = ROOT / "recipes" / "default.toml"


def recipe_commands(path: Path = DEFAULT_RECIPE) -> list[str]:
    """A recipe's commands, as ``make`` runs the whole of it (``recipe.whole``)."""
    r = recipe.load(path)
    return recipe.commands(r, recipe.whole(r), path=str(path.relative_to(ROOT) if path.is_absolute() else path))


def card_evaluation(report: dict | None) -> dict | None:
    """An evaluation report as a card holds it: every figure, without the closed loop's episode by
    episode outcomes (they stay in the report; the card travels in config.json and /v1/model)."""
    if not report or "closed_loop" not in report:
        return report
    closed = {k: {f: v for f, v in r.items() if f != "per_episode"} for k, r in report["closed_loop"].items()}
    return {**report, "closed_loop": closed}


def post_trained_card(run: Path, base: Path, commands: list[str]) -> dict:
    """The card of ``run``'s post-trained checkpoint: its initial model's card (data, its training,
    its commands first), the post-training's settings, and the evaluation of ``run/eval``."""
    base_card = read_config(base)[1]["card"]
    own = read_config(run / "checkpoint")[1]["card"]
    return {
        **base_card,
        "name": own.get("name", base_card.get("name")),
        "post_training": {**own["post_training"], "init": str(base)},  # the same model, where it now lies
        "evaluation": card_evaluation(json.loads((run / "eval" / "report.json").read_text())),
        "commands": [*base_card.get("commands", []), *commands],
    }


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
        "evaluation": card_evaluation(read("eval/report.json")),
    }


INTENDED_USE = [
    "Planning, imagining and counterfactual scoring in highway-env scenes like its training logs (the six "
    "scenarios below, the bird's-eye camera of the README's input contract), through the service or the engine.",
    "A working default for developing and load-testing the serving stack, and a baseline for research on "
    "world-action models, post-training and schedulers.",
]
OUT_OF_SCOPE = [
    "Any real vehicle, and any use where a plan's safety matters: it collides and leaves the road in "
    "highway-env's closed loop far more often than the expert that made its logs (below).",
    "Real camera images, other renderers or other camera geometries: it has only seen highway-env's render.",
    "Traffic and roads unlike the logs': intersections, pedestrians, reversing, speeds above about 30 m/s.",
]


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _bullets(text: str) -> list[str]:
    """``describe_logs``' one sentence, split into bullets at its semicolons outside parentheses."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += {"(": 1, ")": -1}.get(ch, 0)
        if ch == ";" and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    return [f"- {p.strip()}" for p in [*parts, text[start:]]]


def markdown(card: dict, config: dict | None = None, n_parameters: int | None = None) -> str:
    """The model card in the usual form: details, intended and out-of-scope use, training data,
    evaluation (rounded), limitations, how to load and reproduce; the exact commands last."""
    ev = card.get("evaluation") or {}
    lines = [f"# {card['name']}", ""]
    lines += [
        "Discrete-WAM, a discrete vision-action world-policy model for driving, trained on highway-env logs: "
        "one decoder that plans (a decision token, then 40 action tokens edited in parallel), imagines future "
        "camera frames for given actions, and scores how surprising counterfactual actions are.",
        "",
        "## Model details",
        "",
    ]
    if config:
        m = config
        lines += [
            f"- Decoder: Qwen3-style, {m['n_layers']} layers, width {m['d_model']}, {m['n_heads']} heads "
            f"({m['n_kv_heads']} KV), interleaved MRoPE"
            + (f"; {n_parameters / 1e6:.1f} M parameters with the VQ-VAE" if n_parameters else "")
            + ".",
            f"- Vision: a VQ-VAE, {m['codebook_size']} codes, {m['image_height'] // m['patch_size']}x"
            f"{m['image_width'] // m['patch_size']} tokens per {m['image_width']}x{m['image_height']} frame; "
            f"{m['n_context_frames']} context frames {m['context_frame_interval_s']:g} s apart; "
            f"{m['n_future_frames']} imagined frames {m['future_frame_interval_s']:g} s apart.",
            f"- Actions: {m['n_action_tokens']} tokens at {1 / m['action_dt']:g} Hz, each one of a "
            f"{m['action_grid']}x{m['action_grid']} grid of accelerations within +-{m['accel_max']:g} m/s^2; "
            f"decisions: {m['n_lateral']} lateral paths x {m['n_longitudinal']} speed profiles.",
        ]
    lines += [
        "- Weights: bf16 safetensors, memory-mapped at load, the LoRA adapter of the last stage merged at load.",
        "- Training: "
        + ", ".join(f"{k} {v} steps" for k, v in card.get("training_steps", {}).items())
        + f" ({sum(card.get('training_seconds', {}).values()) / 60:.0f} min on 2 CPU cores).",
    ]
    if card.get("post_training"):
        pt = card["post_training"]
        lines.append(
            f"- Post-training: {pt['method'].upper()} (the paper's section 3.2), {pt['steps']} steps of "
            f"{pt['states_per_step']} states x {pt['group']} plans from {pt['init']}."
        )
    lines += ["", "## Intended use", ""] + [f"- {x}" for x in INTENDED_USE]
    lines += ["", "## Out of scope", ""] + [f"- {x}" for x in OUT_OF_SCOPE]
    lines += ["", "## Training data", ""] + _bullets(card["data"])
    lines += ["", "## Evaluation", ""]
    if ev.get("open_loop"):
        lines += [
            f"Open loop on the test split ({ev.get('scenes', '?')} scenes; L2 in metres at 1-4 s, PDMS a "
            "NAVSIM-style score against the logged future):",
            "",
            "| plans | L2 1 s | L2 2 s | L2 3 s | L2 4 s | PDMS |",
            "|---|---|---|---|---|---|",
        ]
        for name, label in (("model", "model"), ("log", "the log itself"), ("constant_velocity", "constant velocity")):
            r = ev["open_loop"][name]
            lines.append(
                f"| {label} | {r['l2_1s']:.2f} | {r['l2_2s']:.2f} | {r['l2_3s']:.2f} | {r['l2_4s']:.2f} | "
                f"{r['pdms']:.3f} |"
            )
        if ev["open_loop"].get("by_scenario"):
            lines += ["", "| scenario | scenes | PDMS model | log | constant velocity |", "|---|---|---|---|---|"]
            for sc, r in ev["open_loop"]["by_scenario"].items():
                lines.append(
                    f"| {sc} | {r['scenes']} | {r['model_pdms']:.2f} | {r['log_pdms']:.2f} | "
                    f"{r['constant_velocity_pdms']:.2f} |"
                )
    if ev.get("schedulers"):
        lines += ["", "Schedulers (test scenes, mean L2 over 1-4 s):", ""]
        lines += ["| scheduler | rounds | mean L2 m | PDMS |", "|---|---|---|---|"]
        lines += [
            f"| {r['scheduler']} | {r['rounds']} | {r['mean_l2']:.2f} | {r['pdms']:.3f} |" for r in ev["schedulers"]
        ]
    if ev.get("closed_loop"):
        cl = ev["closed_loop"]
        n = next(iter(cl.values()))["episodes"]
        lines += [
            "",
            f"Closed loop ({n} episodes of 20 s on the test seeds; the policy replans every 0.5 s and the "
            "project's controller follows each plan; off-road: off every lane):",
            "",
            "| policy | collisions | off-road | either | mean speed m/s |",
            "|---|---|---|---|---|",
        ]
        for k, r in cl.items():
            either = _pct(r["failure_rate"]) if "failure_rate" in r else "-"
            lines.append(
                f"| {k.replace('_', ' ')} | {_pct(r['collision_rate'])} | {_pct(r['offroad_rate'])} | {either} | "
                f"{r['mean_speed']:.1f} |"
            )
        by = {k: r["by_scenario"] for k, r in cl.items() if "by_scenario" in r}
        if by:
            policies = list(by)
            lines += [
                "",
                "By scenario, collisions / off-road:",
                "",
                "| scenario | " + " | ".join(k.replace("_", " ") for k in policies) + " |",
                "|---|" + "---|" * len(policies),
            ]
            for sc in by[policies[0]]:
                cells = [f"{_pct(by[k][sc]['collision_rate'])} / {_pct(by[k][sc]['offroad_rate'])}" for k in policies]
                lines.append(f"| {sc} | " + " | ".join(cells) + " |")
    probes = []
    if w := ev.get("world_model"):
        probes.append(
            f"| imagined frames ({w['scenes']} scenes) | token accuracy {_pct(w['token_accuracy'])}, "
            f"PSNR {w['psnr_db']:.1f} dB |"
        )
    if su := ev.get("surprise"):
        probes.append(
            f"| surprise against PDMS over lateral sweeps | Spearman {su['spearman_per_scene_mean']:.2f} "
            f"per scene, {su['spearman_pooled']:.2f} pooled |"
        )
    if la := ev.get("lane_response"):
        probes.append(
            f"| lane response (plans from off-centre states) | slope {la['slope_y2']:.2f} "
            "(1: back to the lane as the expert) |"
        )
    if br := ev.get("braking"):
        probes.append(
            f"| braking (scenes whose log brakes) | plans {br['model_accel']:.2f} m/s^2 where the log "
            f"brakes {br['log_accel']:.2f} (slope {br['slope']:.2f}) |"
        )
    if cs := ev.get("curve_speed"):
        probes.append(
            f"| curve speed (ego speed at {_pct(cs['slower'])} in curves) | curvature ratio "
            f"{cs['ratio']:.2f} (1: same path; {cs['ratio_same_sideways_acceleration']:.2f}: same sideways "
            "acceleration) |"
        )
    if de := ev.get("decisions"):
        probes.append(
            f"| decision following ({de['scenes']} scenes x top-{de['top_d']} decisions forced, at 4 s) | plans "
            f"spread {de['plan_spread_4s_m']:.1f} m where the decisions ask {de['reachable_spread_4s_m']:.1f} m "
            f"within the grid (coarse {de['coarse_spread_4s_m']:.1f} m); following error "
            f"{de['following_error_4s_m']:.1f} m; plan to its decision's coarse end point "
            f"{de['to_own_coarse_4s_m']:.1f} m, to the argmax plan {de['to_argmax_plan_4s_m']:.1f} m; the argmax "
            f"path braking {abs(de['braking_decision_accel']):.0f} m/s^2: plans {de['braking_plan_accel']:.2f} m/s^2 "
            f"(served {de['served_plan_accel']:.2f}), {_pct(de['braking_plans_share'])} braking |"
        )
    if probes:
        lines += ["", "World model, surprise and response probes:", "", "| probe | result |", "|---|---|", *probes]
    if card.get("limitations"):
        lines += ["", "## Limitations and failure modes", ""] + [f"- {x}" for x in card["limitations"]]
    lines += [
        "",
        "## How to load",
        "",
        "    from model_core import PlanOptions, Scene, load_checkpoint",
        '    engine = load_checkpoint("checkpoints/default")  # verifies every file\'s hash; bf16 on AMX CPUs',
        "    plan = engine.plan([Scene(velocity=(12.0, 0.0), frame_tokens=tokens)], PlanOptions(rounds=3))[0]",
        "",
        "or serve it: `make serve` (the README's first command), `dwam serve --checkpoint DIR`.",
        "",
        "## Reproduce",
        "",
        "`make data train evaluate` runs the recipe from nothing on 2 CPU cores (about 3.5 h); the variants tried "
        "and their figures are in `docs/experiments.md`. The commands this checkpoint was made with, as run:",
        "",
        "<details><summary>commands</summary>",
        "",
        *[f"    {c}" for c in card["commands"]],
        "",
        "</details>",
    ]
    return "\n".join(lines) + "\n"


def render(checkpoint: Path, closed_loop: Path | None, limitations: Path | None) -> str:
    """The Markdown card of a saved checkpoint, from its config.json's card; ``closed_loop``: an
    evaluation report whose closed loop (more seeds) replaces the card's; ``limitations``: a JSON
    list of sentences in place of the card's own."""
    from safetensors import safe_open

    raw = json.loads((checkpoint / "config.json").read_text())
    card = dict(raw["card"])
    if closed_loop is not None:
        report = card_evaluation(json.loads(closed_loop.read_text()))
        card["evaluation"] = {**card["evaluation"], "closed_loop": report["closed_loop"]}
    if limitations is not None:
        card["limitations"] = json.loads(limitations.read_text())
    n = 0
    with safe_open(checkpoint / "model.safetensors", "np") as f:
        for k in f.keys():
            n += int(np.prod(f.get_slice(k).get_shape()))
    return markdown(card, raw["model"], n)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", default="runs/default")
    ap.add_argument("--out", default="checkpoints/stage3")
    ap.add_argument("--logs", nargs="+", default=["data/logs"], help="the log roots the model was trained on")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--commands", default=None, help="JSON list of the commands as run (default: the recipe's)")
    ap.add_argument("--recipe", default=str(DEFAULT_RECIPE), help="the recipe the model was made by")
    ap.add_argument("--limitations", default=None, help="JSON list of sentences: the card's limitations")
    ap.add_argument("--render", default=None, help="only write MODEL_CARD.md beside this saved checkpoint")
    ap.add_argument("--closed-loop", default=None, help="with --render: a report whose closed loop to show")
    ap.add_argument("--post-trained", default=None, help="a post-training run: its checkpoint and eval/report.json")
    ap.add_argument("--base", default=None, help="with --post-trained: its initial checkpoint, whose card it extends")
    args = ap.parse_args(argv)
    if args.render:
        ck = Path(args.render)
        opt = lambda x: Path(x) if x else None  # noqa: E731
        (ck / "MODEL_CARD.md").write_text(render(ck, opt(args.closed_loop), opt(args.limitations)))
        print(f"wrote {ck / 'MODEL_CARD.md'}")
        return
    if args.post_trained:
        if not args.base:
            raise SystemExit("--post-trained needs --base (the initial checkpoint)")
        run, out = Path(args.post_trained), Path(args.out)
        commands = json.loads(Path(args.commands).read_text()) if args.commands else []
        card = post_trained_card(run, Path(args.base), commands or recipe_commands(Path(args.recipe)))
        if args.limitations:
            card["limitations"] = json.loads(Path(args.limitations).read_text())
        copy_with_card(run / "checkpoint", out, card)
        (out / "MODEL_CARD.md").write_text(render(out, None, None))
        print(f"wrote {out} and {out / 'MODEL_CARD.md'}")
        return
    from model_core import ModelConfig

    run = Path(args.run)
    commands = json.loads(Path(args.commands).read_text()) if args.commands else recipe_commands(Path(args.recipe))
    card = build_card(run, [Path(x) for x in args.logs], commands)
    if args.limitations:
        card["limitations"] = json.loads(Path(args.limitations).read_text())
    export(ModelConfig.from_name(args.preset), run, Path(args.out), card)
    (Path(args.out) / "MODEL_CARD.md").write_text(render(Path(args.out), None, None))
    print(f"wrote {args.out} and {Path(args.out) / 'MODEL_CARD.md'}")


if __name__ == "__main__":
    main()
