"""Recipes: a model's whole making as one named TOML file under ``recipes/`` -- the data commands,
the VQ-VAE, the scenes, each training stage with its mix shares named by source, the evaluation,
the card; or a post-training run (``[grpo]``). The Makefile, the model card and any experiment read
the same file, so a variant is a file of its own, not a copy of a shell script.

    python -m training.recipe recipes/default.toml data train evaluate [--run runs/default]
    python -m training.recipe recipes/default.toml all --print      # the commands, not run
    python -m training.recipe recipes/grpo.toml all   # GRPO (the previous default), its evaluation, its card

Parts: ``data`` (``[[data]]``: a ``training.<module>`` command each), ``train`` (``[train]``: VQ-VAE,
dataset over ``[train.sources]``, ``[[train.stages]]``), ``evaluate``, ``card``, ``grpo`` (``[grpo]``:
the states a model drives into, then ``training.grpo`` with its options).
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

PARTS = ("data", "train", "evaluate", "card", "grpo")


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
        _module("vq", [*t["vq"][:2], "--run", run, *t["vq"][2:]]),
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


def commands(recipe: dict, parts: list[str], run: str | None = None, path: str | None = None) -> list[str]:
    """The shell command lines of these parts of the recipe, in order (``python`` for the interpreter);
    ``path``, the recipe's file, for a post-trained card to list the recipe's own commands."""
    run = run or recipe.get("run", "runs/default")
    out: list[str] = []
    for part in parts:
        if part not in recipe and part != "card":
            raise ValueError(f"the recipe has no [{part}]")
        if part == "data":
            out += [_module(d["module"], d["args"]) for d in recipe["data"]]
        elif part == "train":
            out += train_commands(recipe["train"], run)
        elif part == "evaluate":
            ev = recipe["evaluate"]
            out.append(
                _module(
                    "evaluate",
                    ["--checkpoint", f"{run}/checkpoint", *ev["args"], "--run", run, "--out", f"{run}/eval"],
                )
            )
        elif part == "card":
            card = recipe.get("card", {})
            dest = card.get("out", "checkpoints/default")
            if "grpo" in recipe:  # the post-trained checkpoint, with its initial model's card and its own figures
                args = ["--post-trained", run, "--base", recipe["grpo"]["init"], "--out", dest]
                args += ["--recipe", path] if path else []
            else:
                args = ["--run", run, "--logs", *card.get("logs", list(recipe["train"]["sources"].values()))]
                args += ["--out", dest]
            if limits := card.get("limitations"):
                args += ["--limitations", limits]
            out.append(_module("card", args))
        else:  # grpo
            g = recipe["grpo"]
            out.append(_module("dagger", ["--checkpoint", g["init"], "--out", g["states"], *g["states_args"]]))
            out.append(
                _module(
                    "grpo",
                    [
                        "--init",
                        g["init"],
                        "--states",
                        g["states"],
                        "--run",
                        run,
                        "--out",
                        f"{run}/checkpoint",
                        *g["args"],
                    ],
                )
            )
    return out


def whole(recipe: dict) -> list[str]:
    """The parts ``all`` runs: a model from nothing (data to card), or a post-training run (then its
    evaluation and card where the recipe has them)."""
    if "train" in recipe:
        return ["data", "train", "evaluate", "card"]
    return ["grpo", *[p for p in ("evaluate", "card") if p in recipe]]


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
