"""Recipes: a model's whole making as one named TOML file under ``recipes/`` -- the data commands,
the VQ-VAE, the scenes, each training stage with its mix shares named by source, the evaluation,
the card; or a post-training run (``[grpo]``, ``[outcomes]``). The Makefile, the model card and any
experiment read the same file, so a variant is a file of its own, not a copy of a shell script.

    python -m training.recipe recipes/default.toml data train evaluate [--run runs/default]
    python -m training.recipe recipes/default.toml all --print      # the commands, not run
    python -m training.recipe recipes/grpo.toml all            # GRPO, its evaluation, its card
    python -m training.recipe recipes/decision-head.toml all   # its decision head on every outcome
    python -m training.recipe recipes/scene.toml all           # the default checkpoint: its scene term

Parts, each table typed by its command's settings (``training.configs``): ``data`` (``[[data]]``:
``module = "collect"`` or ``"offsets"`` and that command's settings), ``train`` (``[train]``: the
VQ-VAE's settings, the dataset over ``[train.sources]``, ``[[train.stages]]``), ``grpo``
(``[grpo]``: ``[grpo.drive]`` the states the initial model drives into, ``training.dagger``'s
settings; ``[grpo.config]`` GRPO's), ``outcomes`` (``[outcomes]``: ``[[outcomes.steps]]`` in order,
each a ``states``, a ``fit``, a ``scene`` or a ``risk`` table), ``oracle`` (its validation report, beside the
model in the card), ``evaluate`` (one table, or several, each with its ``out``), ``card``. In the tables
``{run}`` and ``{init}`` stand for the run directory and the post-training's initial checkpoint; a
key that is not a setting of its command is an error naming it.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

from .configs import (
    CollectConfig,
    DaggerConfig,
    EvaluateConfig,
    FitConfig,
    GRPOConfig,
    OffsetsConfig,
    OracleConfig,
    RiskConfig,
    SceneConfig,
    StatesConfig,
    VQConfig,
    recipe_flags,
)

DATA = {"collect": CollectConfig, "offsets": OffsetsConfig}  # the commands a [[data]] entry may run
# the tables an [[outcomes.steps]] entry may be: ``training.outcomes states`` / ``fit``, ``training.scene``,
# ``training.risk``
OUTCOMES_STEPS = {"states": StatesConfig, "fit": FitConfig, "scene": SceneConfig, "risk": RiskConfig}

PARTS = ("data", "train", "grpo", "outcomes", "oracle", "evaluate", "card")
# the Makefile's target for each recipe the default checkpoint is made by, in the order they run
MAKE_TARGETS = {
    "recipes/default.toml": "make data train evaluate",
    "recipes/grpo.toml": "make grpo",
    "recipes/decision-head.toml": "make decision-head",
    "recipes/scene.toml": "make default",
}


def load(path: str | Path) -> dict:
    with open(path, "rb") as f:
        recipe = tomllib.load(f)
    unknown = set(recipe) - {"description", "run", *PARTS}
    if unknown:
        raise ValueError(f"{path}: unknown sections {sorted(unknown)}")
    return recipe


def _num(x: float) -> str:
    return f"{x:g}"


def _module(name: str, args: list) -> str:
    return shlex.join(["python", "-m", f"training.{name}", *[str(a) for a in args]])


def mix_args(mix: dict, sources: dict) -> list[str]:
    """Named shares -> ``train --mix`` in the sources' order (0 for the unnamed)."""
    unknown = set(mix) - set(sources)
    if unknown:
        raise ValueError(f"mix names {sorted(unknown)}, not among the sources {list(sources)}")
    return ["--mix", *[_num(mix.get(name, 0)) for name in sources]]


def train_commands(t: dict, run: str) -> list[str]:
    sources = t["sources"]
    steps = [str(s) for s in t["steps"]]
    out = [
        _module("vq", [*_typed(VQConfig, t["vq"], "[train] vq", run, None, fixed=("run",)), "--run", run]),
        _module("dataset", ["--logs", *sources.values(), "--run", run]),
    ]
    for st in t["stages"]:
        here = run
        if sub := st.get("run"):
            here = f"{run}/{sub}"
            if not any(s.get("run") == sub for s in t["stages"][: t["stages"].index(st)]):
                out.append(
                    f"mkdir -p {here} && ln -sf ../scenes_train.npz ../stage1.safetensors ../vq.safetensors {here}/"
                )
        args = ["--run", here, "--stage", st["stage"], "--steps", *steps]
        if init := st.get("init"):
            args += ["--init", f"{run}/{init}"]
        args += mix_args(st["mix"], sources)
        if "full_noise" in st:
            args += ["--full-noise", _num(st["full_noise"])]
        if "brake_weight" in st:
            args += ["--brake-weight", _num(st["brake_weight"])]
        if out_dir := st.get("out"):
            args += ["--out", f"{here}/{out_dir}"]
        out.append(_module("train", args))
    return out


def init_of(recipe: dict) -> str | None:
    """The post-training's initial checkpoint (``[grpo]`` or ``[outcomes]``'s ``init``)."""
    for part in ("grpo", "outcomes"):
        if part in recipe:
            return recipe[part]["init"]
    return None


def _typed(cls, table: dict, where: str, run: str, init: str | None, fixed: tuple[str, ...] = ()) -> list[str]:
    """A typed table's flags, ``{run}`` and ``{init}`` filled in; ``fixed``: keys the recipe sets itself."""
    if given := [k for k in fixed if k in table]:
        raise ValueError(f"{where}: {', '.join(given)} is set by the recipe")
    fill = lambda v: v.format(run=run, init=init) if isinstance(v, str) else v  # noqa: E731
    filled = {k: [fill(x) for x in v] if isinstance(v, list) else fill(v) for k, v in table.items()}
    return recipe_flags(cls, filled, where)


def outcomes_commands(o: dict, run: str) -> list[str]:
    unknown = set(o) - {"init", "steps"}
    if unknown:
        raise ValueError(f"[outcomes]: unknown keys {sorted(unknown)}")
    out = []
    for i, step in enumerate(o["steps"]):
        if len(step) != 1 or next(iter(step)) not in OUTCOMES_STEPS:
            raise ValueError(f"[[outcomes.steps]] {i + 1}: one table, {', '.join(OUTCOMES_STEPS)}, not {sorted(step)}")
        kind, table = next(iter(step.items()))
        flags = _typed(OUTCOMES_STEPS[kind], table, f"outcomes step {i + 1}", run, o["init"])
        out.append(_module(kind, flags) if kind in ("scene", "risk") else _module("outcomes", [kind, *flags]))
    return out


def commands(recipe: dict, parts: list[str], run: str | None = None, path: str | None = None) -> list[str]:
    """The shell command lines of these parts of the recipe, in order (``python`` for the interpreter);
    ``path``, the recipe's file, for a post-trained card to list the recipe's own commands."""
    run = run or recipe.get("run", "runs/default")
    init = init_of(recipe)
    out: list[str] = []
    for part in parts:
        if part not in recipe and part != "card":
            raise ValueError(f"the recipe has no [{part}]")
        if part == "data":
            for i, d in enumerate(recipe["data"]):
                settings = {k: v for k, v in d.items() if k != "module"}
                if d.get("module") not in DATA:
                    raise ValueError(f"[[data]] {i + 1}: module must be one of {sorted(DATA)}")
                out.append(_module(d["module"], _typed(DATA[d["module"]], settings, f"[[data]] {i + 1}", run, init)))
        elif part == "train":
            out += train_commands(recipe["train"], run)
        elif part == "outcomes":
            out += outcomes_commands(recipe["outcomes"], run)
        elif part == "oracle":
            flags = _typed(OracleConfig, recipe["oracle"], "[oracle]", run, init, fixed=("out",))
            out.append(_module("oracle", [*flags, "--out", f"{run}/oracle.json"]))
        elif part == "evaluate":
            evs = recipe["evaluate"]
            for i, ev in enumerate(evs if isinstance(evs, list) else [evs]):
                ev = {"checkpoint": "{run}/checkpoint", "out": "{run}/eval", **ev}
                if "train" in recipe:  # the run's loss curves
                    ev["run"] = "{run}"
                out.append(_module("evaluate", _typed(EvaluateConfig, ev, f"[evaluate] {i + 1}", run, init)))
        elif part == "card":
            card = recipe.get("card", {})
            dest = card.get("out", "checkpoints/default")
            if init is not None:  # the post-trained checkpoint, with its initial model's card and its own figures
                flag = "--post-trained" if "grpo" in recipe else "--decision-head"
                args = [flag, run, "--base", init, "--out", dest]
                args += ["--oracle", f"{run}/oracle.json"] if "oracle" in recipe else []
                args += ["--recipe", path] if path else []
            else:
                args = ["--run", run, "--logs", *card.get("logs", list(recipe["train"]["sources"].values()))]
                args += ["--out", dest]
            if limits := card.get("limitations"):
                args += ["--limitations", limits]
            out.append(_module("card", args))
        else:  # grpo
            g = recipe["grpo"]
            unknown = set(g) - {"init", "states", "drive", "config"}
            if unknown:
                raise ValueError(f"[grpo]: unknown keys {sorted(unknown)}")
            drive = _typed(DaggerConfig, g.get("drive", {}), "[grpo.drive]", run, init, fixed=("checkpoint", "out"))
            out.append(_module("dagger", ["--checkpoint", g["init"], "--out", g["states"], *drive]))
            config = _typed(GRPOConfig, g.get("config", {}), "[grpo.config]", run, init)
            out.append(
                _module(
                    "grpo",
                    ["--init", g["init"], "--states", g["states"], "--run", run, "--out", f"{run}/checkpoint", *config],
                )
            )
    return out


def whole(recipe: dict) -> list[str]:
    """The parts ``all`` runs: a model from nothing (data to card), or a post-training run (then its
    evaluation and card where the recipe has them)."""
    if "train" in recipe:
        return ["data", "train", "evaluate", "card"]
    return [p for p in PARTS if p in recipe]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recipe", help="a recipes/*.toml file")
    ap.add_argument("parts", nargs="+", choices=[*PARTS, "all"])
    ap.add_argument("--run", default=None, help="the run directory (default: the recipe's)")
    ap.add_argument("--print", action="store_true", help="print the commands instead of running them")
    args = ap.parse_args(argv)
    recipe = load(args.recipe)
    parts = whole(recipe) if "all" in args.parts else args.parts
    for cmd in commands(recipe, parts, args.run, args.recipe):
        if args.print:
            print(cmd)
            continue
        print(f"+ {cmd}", flush=True)
        runnable = cmd.replace("python -m ", f"{shlex.quote(sys.executable)} -m ")
        subprocess.run(runnable, shell=True, check=True)


if __name__ == "__main__":
    main()
