"""The post-training commands' settings, one dataclass each: ``training.grpo`` (``GRPOConfig``),
``training.outcomes states`` (``StatesConfig``) and ``fit`` (``FitConfig``). A command-line flag
per field (``add_flags``, read back by ``from_flags``), and a recipe's table checked against the
same fields (``recipe_flags``): a recipe, the command line and the code's defaults describe a run
in one vocabulary. The defaults are the adopted runs' (the default checkpoint's card)."""

from __future__ import annotations

import argparse
import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any


@dataclass
class GRPOConfig:
    """``training.grpo``: grpo v8 of ``docs/experiments.md``."""

    steps: int = 100
    states_per_step: int = 6
    group: int = 8  # G plans per state, under the argmax decision
    temperature: float = 0.0  # 0: the plans of a group differ by their initial noise alone
    rounds: int = 3
    clip: float = 0.2  # epsilon
    kl: float = 0.04  # beta
    penalty: float = 0.5  # subtracted per collision and per leaving the drivable area
    normalise: bool = True  # advantages over the group's standard deviation
    inner: int = 4  # updates per sampled batch
    lr: float = 1e-3
    warmup: int = 5
    seed: int = 0
    eval_every: int = 20
    refresh_every: int = 25  # 0: the given states only
    refresh_episodes: int = 1  # per scenario
    expert: bool = True  # the expert's plan replaces a group's last sample (an off-policy candidate)
    estimator_full: float = 1.0  # share of the estimator's rows with every action token corrupted


@dataclass
class StatesConfig:
    """``training.outcomes states``: a model drives episodes of a split; every replan's state kept."""

    checkpoint: str  # the model that drives
    out: str = "data/outcomes"
    split: str = "train"
    episodes: int = 10  # seeds of the split per scenario
    first_seed: int = 0
    scenarios: list[str] = field(default_factory=list)  # none: every scenario
    seconds: float = 20.0
    beta: float = 0.5  # share of the replans where the oracle's pick is followed
    paths: str = "arcs-8m"  # the oracle's path set
    threads: int = 0  # torch threads; 0: one per core (1 each for runs side by side)


@dataclass
class FitConfig:
    """``training.outcomes fit``: the default's last fit (the path term, from the basis-fitted head)."""

    init: str
    out: str
    states: list[str] = field(default_factory=lambda: ["data/outcomes"])  # roots of recorded states
    paths: str = "arcs-8m"
    tube: float = 0.3  # the decision tube, m/s^2 (ModelConfig.decision_tube_mps2)
    tau: float = 0.05  # the soft targets' temperature
    steps: int = 1200
    lr: float = 1e-3
    basis: int = 10  # basis centres per axis (decision_basis); 0: free rows
    tower: bool = False  # fit a decision tower with the head (training.decision_heads)
    path_head: bool = True  # fit the head's path term (model_core.path_head)
    batch: int = 128  # states per step of a tower's or path term's fit
    workers: int = 0  # processes that score; 0: one per core


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _fields(cls) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls)]


def _is_list(hint) -> bool:
    return typing.get_origin(hint) is list


def add_flags(ap: argparse.ArgumentParser, cls, choices: dict[str, list] | None = None) -> None:
    """A flag per field of ``cls``: ``--name-with-dashes``, a bool as ``--x`` / ``--no-x``, a list
    field as several values; the default is the field's, a field without one a required flag."""
    for f, hint in _fields(cls):
        kw: dict[str, Any] = {"choices": (choices or {}).get(f.name)}
        if f.default is not dataclasses.MISSING:
            kw["default"] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            kw["default"] = f.default_factory()
        else:
            kw["required"] = True
        if hint is bool:
            ap.add_argument(_flag(f.name), action=argparse.BooleanOptionalAction, **kw)
        elif _is_list(hint):
            ap.add_argument(_flag(f.name), nargs="*", type=typing.get_args(hint)[0], **kw)
        else:
            ap.add_argument(_flag(f.name), type=hint, **kw)


def from_flags(cls, args: argparse.Namespace):
    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})


def recipe_flags(cls, table: dict, where: str) -> list[str]:
    """A recipe's table -> the command's flags: every key a field of ``cls`` (else an error naming
    the key and ``where`` it is), of the field's type; only the keys given (the rest keep the
    code's defaults)."""
    fields = dict((f.name, hint) for f, hint in _fields(cls))
    out: list[str] = []
    for key, value in table.items():
        if key not in fields:
            raise ValueError(f"{where}: unknown setting {key!r} (settings: {', '.join(fields)})")
        hint = fields[key]
        if hint is bool:
            if not isinstance(value, bool):
                raise ValueError(f"{where}: {key} must be true or false")
            out.append(_flag(key) if value else "--no-" + key.replace("_", "-"))
            continue
        values = value if _is_list(hint) else [value]
        kind = typing.get_args(hint)[0] if _is_list(hint) else hint
        if not isinstance(value, list) and _is_list(hint) or isinstance(value, list) and not _is_list(hint):
            raise ValueError(f"{where}: {key} must be {'a list' if _is_list(hint) else 'one value'}")
        for v in values:
            if isinstance(v, bool) or not isinstance(v, kind if kind is not float else (int, float)):
                raise ValueError(f"{where}: {key} must be of type {kind.__name__}, not {type(v).__name__}")
        out += [_flag(key), *[f"{v:g}" if isinstance(v, float) else str(v) for v in values]]
    return out
