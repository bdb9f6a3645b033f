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

from model_core.checkpoint import ADAPTER_WEIGHTS, copy_with_card, read_config

from . import recipe
from .card_markdown import markdown
from .train import export

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RECIPE = ROOT / "recipes" / "default.toml"


def _relative(path: Path) -> str:
    return str(path.relative_to(ROOT) if path.is_absolute() else path)


def recipe_commands(path: Path = DEFAULT_RECIPE) -> list[str]:
    """A recipe's commands, as ``make`` runs the whole of it (``recipe.whole``)."""
    r = recipe.load(path)
    return recipe.commands(r, recipe.whole(r), path=_relative(path))


def recipe_entry(path: Path) -> dict:
    """What the card says of a recipe the checkpoint was made by: its file, its ``make`` target,
    its description and where its card goes."""
    r, name = recipe.load(path), _relative(path)
    entry = {"recipe": name, "description": r.get("description", ""), "out": r.get("card", {}).get("out")}
    return {**entry, "make": recipe.MAKE_TARGETS.get(name, f"python -m training.recipe {name} all")}


def recipes_after(base_card: dict, made_by: dict) -> list[dict]:
    """The recipes a checkpoint was made by: its base's, each read again from its file where it
    still lies (its make target and card as they are now: a later recipe may have taken over the
    base's), then ``made_by``."""
    entries = base_card.get("recipes", [])
    return [recipe_entry(ROOT / e["recipe"]) if (ROOT / e["recipe"]).is_file() else e for e in entries] + [made_by]


def card_evaluation(report: dict | None) -> dict | None:
    """An evaluation report as a card holds it: every figure, without the closed loop's episode by
    episode outcomes (they stay in the report; the card travels in config.json and /v1/model)."""
    if not report or "closed_loop" not in report:
        return report
    closed = {k: {f: v for f, v in r.items() if f != "per_episode"} for k, r in report["closed_loop"].items()}
    return {**report, "closed_loop": closed}


def post_trained_card(run: Path, base: Path, commands: list[str], made_by: dict) -> dict:
    """The card of ``run``'s post-trained checkpoint: its initial model's card (data, its training,
    its commands and recipes first), the post-training's settings, and the evaluation of ``run/eval``;
    ``made_by``: its recipe (``recipe_entry``)."""
    base_card = read_config(base)[1]["card"]
    own = read_config(run / "checkpoint")[1]["card"]
    return {
        **base_card,
        "name": own.get("name", base_card.get("name")),
        "post_training": {**own["post_training"], "init": str(base)},  # the same model, where it now lies
        "evaluation": card_evaluation(json.loads((run / "eval" / "report.json").read_text())),
        "commands": [*base_card.get("commands", []), *commands],
        "recipes": recipes_after(base_card, made_by),
    }


# the evaluation's sections that describe the policy's plans (a new decision head changes them);
# the world model's (imagined frames, surprise) depend on the backbone alone
POLICY_SECTIONS = ("open_loop", "schedulers", "lane_response", "braking", "curve_speed", "decisions")
WORLD_SECTIONS = ("world_model", "surprise")


def decision_head_card(run: Path, base: Path, commands: list[str], made_by: dict, oracle: list[Path]) -> dict:
    """The card of ``run``'s checkpoint, its initial model ``base`` with a decision head fitted to
    every decision's outcome (``training.outcomes fit``) or with the head's scene term
    (``training.scene``), and the risk's calibration where made (``training.risk``): the base's
    card (data, training, post-training, commands first), the fit's report, the closed loop of
    ``run/eval-test`` beside the base's other policies on the same episodes, the model's
    validation closed loop (``run/eval-val``) beside the oracle's reports (``training.oracle``;
    without, the base's oracle and expert rows on the same seeds). The base's figures of
    the policy's plans, which the new head changes, are left out; the world model's stay (its
    weights are the base's), or come from ``run/eval-test`` where it measured them."""
    base_card = read_config(base)[1]["card"]
    own = read_config(run / "checkpoint")[1]["card"]
    test_report = card_evaluation(json.loads((run / "eval-test" / "report.json").read_text()))
    test = test_report["closed_loop"]["model"]
    val = card_evaluation(json.loads((run / "eval-val" / "report.json").read_text()))["closed_loop"]["model"]
    closed = dict(base_card["evaluation"]["closed_loop"])
    if closed["model"]["seeds"] != test["seeds"]:
        raise SystemExit(f"{run / 'eval-test'}: not the base card's closed-loop seeds {closed['model']['seeds']}")
    evaluation = {k: v for k, v in base_card["evaluation"].items() if k not in POLICY_SECTIONS}
    evaluation.update({k: test_report[k] for k in WORLD_SECTIONS if k in test_report})
    evaluation["closed_loop"] = {**closed, "model": test}
    # the base's oracle and expert rows, on the same validation seeds, where no oracle is given
    kept = base_card.get("validation_closed_loop", {}) if not oracle else {}
    same = kept.get("model", {}).get("seeds") == val["seeds"]
    beside = {"model": val, **{k: v for k, v in kept.items() if k != "model" and same}}
    for path in oracle:
        r = json.loads(path.read_text())
        if r["seeds"] != val["seeds"]:
            raise SystemExit(f"{path}: not the validation closed loop's seeds {val['seeds']}")
        beside[f"oracle, {r['vocabulary']}"] = r["oracle"]
        beside.setdefault("expert", r.get("expert"))
    # each head's report: the base's where the run kept its head, the run's own (made from the base) where
    # it fitted one (``training.outcomes fit``, ``training.scene``)
    heads = {
        name: own[name] if own[name] == base_card.get(name) else {**own[name], "init": str(base)}
        for name in ("decision_head", "scene_head")
        if name in own
    }
    if "risk" in own:  # the counterfactuals' risk calibrated on it (``training.risk``)
        heads["risk"] = own["risk"]
    return {
        **base_card,
        "name": own.get("name", base_card.get("name")),
        **heads,
        "evaluation": evaluation,
        "validation_closed_loop": {k: v for k, v in beside.items() if v},
        "commands": [*base_card.get("commands", []), *commands],
        "recipes": recipes_after(base_card, made_by),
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


def build_card(run: Path, logs: list[Path], commands: list[str], made_by: dict) -> dict:
    read = lambda name: json.loads((run / name).read_text()) if (run / name).exists() else None  # noqa: E731
    train = read("train_report.json") or {}
    return {
        "name": "discrete-wam-tiny",
        "trained": True,
        "data": describe_logs(*logs),
        "commands": commands,
        "recipes": [made_by],
        "seeds": {"collection": "episode seed", "training": 0},
        "training_seconds": {
            k: round(v["seconds"]) for k, v in train.items() if isinstance(v, dict) and "seconds" in v
        },
        "training_steps": {k: v["steps"] for k, v in train.items() if isinstance(v, dict) and "steps" in v},
        "vq_eval": read("vq_eval.json"),
        "evaluation": card_evaluation(read("eval/report.json")),
    }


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
    return markdown(card, raw["model"], n, adapter=(checkpoint / ADAPTER_WEIGHTS).is_file())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", default="runs/default")
    ap.add_argument("--out", default="checkpoints/stage3")
    ap.add_argument("--logs", nargs="+", default=["data/logs"], help="the log roots the model was trained on")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--commands", default=None, help="JSON list of the commands (default: the recipe's)")
    ap.add_argument("--recipe", default=str(DEFAULT_RECIPE), help="the recipe the model was made by")
    ap.add_argument("--limitations", default=None, help="JSON list of sentences: the card's limitations")
    ap.add_argument("--render", default=None, help="only write MODEL_CARD.md beside this saved checkpoint")
    ap.add_argument("--closed-loop", default=None, help="with --render: a report whose closed loop to show")
    ap.add_argument("--post-trained", default=None, help="a post-training run: its checkpoint and eval/report.json")
    ap.add_argument("--base", default=None, help="with --post-trained: its initial checkpoint, whose card it extends")
    ap.add_argument(
        "--decision-head", default=None, help="a decision-head run (outcomes fit): checkpoint, eval-val, eval-test"
    )
    ap.add_argument("--oracle", nargs="*", default=[], help="with --decision-head: training.oracle reports (val)")
    args = ap.parse_args(argv)
    if args.render:
        ck = Path(args.render)
        opt = lambda x: Path(x) if x else None  # noqa: E731
        (ck / "MODEL_CARD.md").write_text(render(ck, opt(args.closed_loop), opt(args.limitations)))
        print(f"wrote {ck / 'MODEL_CARD.md'}")
        return
    if args.decision_head or args.post_trained:  # a card on top of its initial model's
        if not args.base:
            raise SystemExit(f"--{'decision-head' if args.decision_head else 'post-trained'} needs --base")
        out, base = Path(args.out), Path(args.base)
        commands = json.loads(Path(args.commands).read_text()) if args.commands else recipe_commands(Path(args.recipe))
        made_by = recipe_entry(Path(args.recipe))
        if args.decision_head:
            run = Path(args.decision_head)
            card = decision_head_card(run, base, commands, made_by, [Path(p) for p in args.oracle])
        else:
            run = Path(args.post_trained)
            card = post_trained_card(run, base, commands, made_by)
        if args.limitations:
            card["limitations"] = json.loads(Path(args.limitations).read_text())
        copy_with_card(run / "checkpoint", out, card)
        (out / "MODEL_CARD.md").write_text(render(out, None, None))
        print(f"wrote {out} and {out / 'MODEL_CARD.md'}")
        return
    from model_core import ModelConfig

    run = Path(args.run)
    commands = json.loads(Path(args.commands).read_text()) if args.commands else recipe_commands(Path(args.recipe))
    card = build_card(run, [Path(x) for x in args.logs], commands, recipe_entry(Path(args.recipe)))
    if args.limitations:
        card["limitations"] = json.loads(Path(args.limitations).read_text())
    export(ModelConfig.from_name(args.preset), run, Path(args.out), card)
    (Path(args.out) / "MODEL_CARD.md").write_text(render(Path(args.out), None, None))
    print(f"wrote {args.out} and {Path(args.out) / 'MODEL_CARD.md'}")


if __name__ == "__main__":
    main()
