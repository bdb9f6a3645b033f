"""Recipes: every command one its module takes, mix shares named by source, the Makefile's targets."""

import importlib
import re
import shlex
from pathlib import Path

import pytest

from training import recipe
from training.card import recipe_commands
from training.recipe import mix_args


def test_every_recipe_command_is_one_its_module_takes(capsys):
    """Each command of every recipe under recipes/ names a training module and only flags that
    module's parser has (a renamed or dropped flag fails here, not hours into a run); the default's
    card lists the default recipe's commands; the Makefile's targets run the recipes."""
    root = Path(__file__).resolve().parents[2]
    helps: dict[str, str] = {}
    for path in sorted((root / "recipes").glob("*.toml")):
        r = recipe.load(path)
        for cmd in recipe.commands(r, recipe.whole(r), path=str(path)):
            for piece in cmd.split(" && "):
                argv = shlex.split(piece)
                if argv[0] != "python":
                    continue
                module = argv[2]
                if module not in helps:
                    with pytest.raises(SystemExit):
                        importlib.import_module(module).main(["--help"])
                    helps[module] = capsys.readouterr().out
                for flag in (a for a in argv[3:] if a.startswith("--")):
                    assert re.search(rf"{re.escape(flag)}\b", helps[module]), (path.name, module, flag)
    assert recipe_commands()[0] == "python -m training.collect --out data/logs --episodes 80"
    assert recipe_commands()[-1].startswith("python -m training.card --run runs/default --logs data/logs")
    makefile = (root / "Makefile").read_text()
    for part in ("data", "train", "evaluate"):
        assert re.search(rf"^{part}: .*\n\t\$\(PY\) -m training.recipe \$\(RECIPE\) {part}", makefile, re.M), part
    assert "-m training.recipe $(GRPO_RECIPE) all" in makefile


def test_mix_shares_are_named_by_source():

    sources = {"logs": "data/logs", "offsets": "data/offsets", "speeds": "data/speeds"}
    assert mix_args({"speeds": 0.25, "logs": 0.75}, sources) == ["--mix", "0.75", "0", "0.25"]

    with pytest.raises(ValueError, match="dagger"):
        mix_args({"dagger": 1}, sources)
