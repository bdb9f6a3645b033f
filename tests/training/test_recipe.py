"""Recipes: every command one its module takes, typed tables, mix shares named by source, the
Makefile's targets."""

import argparse
import importlib
import re
import shlex
from pathlib import Path

import pytest

from training import recipe
from training.card import recipe_commands
from training.configs import FitConfig, GRPOConfig, StatesConfig, add_flags, from_flags, recipe_flags
from training.recipe import mix_args

ROOT = Path(__file__).resolve().parents[2]


def test_every_recipe_command_is_one_its_module_takes(capsys):
    """Each command of every recipe under recipes/ names a training module and only flags that
    module's parser has (a renamed or dropped flag fails here, not hours into a run); the default's
    card lists the default recipe's commands; the Makefile's targets run the recipes."""
    root = ROOT
    helps: dict[tuple, str] = {}
    for path in sorted((root / "recipes").glob("*.toml")):
        r = recipe.load(path)
        for cmd in recipe.commands(r, recipe.whole(r), path=str(path)):
            for piece in cmd.split(" && "):
                argv = shlex.split(piece)
                if argv[0] != "python":
                    continue
                module = argv[2]
                sub = argv[3:4] if len(argv) > 3 and not argv[3].startswith("--") else []  # a subcommand
                key = (module, *sub)
                if key not in helps:
                    with pytest.raises(SystemExit):
                        importlib.import_module(module).main([*sub, "--help"])
                    helps[key] = capsys.readouterr().out
                for flag in (a for a in argv[3:] if a.startswith("--")):
                    assert re.search(rf"{re.escape(flag)}\b", helps[key]), (path.name, key, flag)
    assert recipe_commands()[0] == "python -m training.collect --out data/logs --episodes 80"
    assert recipe_commands()[-1].startswith("python -m training.card --run runs/default --logs data/logs")
    makefile = (root / "Makefile").read_text()
    for part in ("data", "train", "evaluate"):
        assert re.search(rf"^{part}: .*\n\t\$\(PY\) -m training.recipe \$\(RECIPE\) {part}", makefile, re.M), part
    for name, target in recipe.MAKE_TARGETS.items():  # the card's Reproduce names these
        assert (root / name).is_file(), name
        for part in target.split()[1:]:
            assert re.search(rf"^{part}: ", makefile, re.M), target
    assert "-m training.recipe $(GRPO_RECIPE) all" in makefile
    assert re.search(r"^default: .*\n\t\$\(PY\) -m training.recipe \$\(DEFAULT_RECIPE\) all", makefile, re.M)


def test_a_recipes_typed_table_is_the_commands_own_settings():
    """A table's keys are its dataclass's fields, of their types, else an error naming the key and
    where it is; the flags it makes, parsed by the command's own parser, give back the same values
    (bools both ways, lists as several values), and the keys not given keep the code's defaults;
    a flag's help is its field's comment."""
    table = {"checkpoint": "ck", "episodes": 3, "scenarios": ["merge", "racetrack"], "beta": 1}
    flags = recipe_flags(StatesConfig, table, "here")
    ap = argparse.ArgumentParser()
    add_flags(ap, StatesConfig)
    assert "seeds of the split per scenario (default: 10)" in " ".join(ap.format_help().split())  # its comment
    got = from_flags(StatesConfig, ap.parse_args(flags))
    assert got == StatesConfig(checkpoint="ck", episodes=3, scenarios=["merge", "racetrack"], beta=1.0)
    fit = recipe_flags(FitConfig, {"init": "a", "out": "b", "path_head": False, "tower": True}, "here")
    assert "--no-path-head" in fit and "--tower" in fit
    ap = argparse.ArgumentParser()
    add_flags(ap, FitConfig)
    assert from_flags(FitConfig, ap.parse_args(fit)) == FitConfig(init="a", out="b", path_head=False, tower=True)
    with pytest.raises(SystemExit):  # a field without a default is a required flag
        ap.parse_args(["--init", "a"])
    with pytest.raises(ValueError, match="here: unknown setting 'step'"):
        recipe_flags(GRPOConfig, {"step": 3}, "here")
    with pytest.raises(ValueError, match="steps must be of type int"):
        recipe_flags(GRPOConfig, {"steps": "3"}, "here")
    with pytest.raises(ValueError, match="expert must be true or false"):
        recipe_flags(GRPOConfig, {"expert": 1}, "here")
    with pytest.raises(ValueError, match="states must be a list"):
        recipe_flags(FitConfig, {"states": "data/outcomes"}, "here")
    with pytest.raises(ValueError, match=r"\[\[data\]\] 1: unknown setting 'episode'"):
        recipe.commands({"data": [{"module": "collect", "episode": 3}]}, ["data"])
    with pytest.raises(ValueError, match="headway must hold 2 values"):
        recipe.commands({"data": [{"module": "collect", "headway": [0.5]}]}, ["data"])
    with pytest.raises(ValueError, match="out is set by the recipe"):
        recipe.commands({"oracle": {"out": "x.json"}}, ["oracle"])


def test_the_decision_head_recipe_runs_its_steps_in_order():
    """``[[outcomes.steps]]`` in the file's order, ``{run}`` and ``{init}`` filled in; the default's
    card from the base's with the oracle's report; a step with two tables is refused."""
    r = recipe.load(ROOT / "recipes" / "decision-head.toml")
    cmds = recipe.commands(r, recipe.whole(r), run="runs/x", path="recipes/decision-head.toml")
    kinds = [c.split()[3] if "training.outcomes" in c else c.split()[2] for c in cmds]
    assert kinds[:7] == ["states", "states", "fit", "states", "states", "states", "fit"]
    assert kinds[7:] == ["training.oracle", "training.evaluate", "training.evaluate", "training.card"]
    assert f"--checkpoint {r['outcomes']['init']} " in cmds[0] and "--out runs/x/basis/checkpoint" in cmds[2]
    assert "--checkpoint runs/x/basis/checkpoint " in cmds[3] and cmds[6].endswith("--out runs/x/checkpoint")
    assert cmds[-1].startswith(f"python -m training.card --decision-head runs/x --base {r['outcomes']['init']}")
    assert "--oracle runs/x/oracle.json" in cmds[-1] and "--out runs/x/eval-test" in cmds[-2]
    bad = {"outcomes": {"init": "a", "steps": [{"states": {"checkpoint": "a"}, "fit": {}}]}}
    with pytest.raises(ValueError, match="one table, states, fit, scene"):
        recipe.commands(bad, ["outcomes"])


def test_mix_shares_are_named_by_source():

    sources = {"logs": "data/logs", "offsets": "data/offsets", "speeds": "data/speeds"}
    assert mix_args({"speeds": 0.25, "logs": 0.75}, sources) == ["--mix", "0.75", "0", "0.25"]

    with pytest.raises(ValueError, match="dagger"):
        mix_args({"dagger": 1}, sources)
