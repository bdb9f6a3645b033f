"""The settings of the commands a recipe runs, one dataclass each: the data (``training.collect``:
``CollectConfig``, ``training.offsets``: ``OffsetsConfig``, ``training.dagger``: ``DaggerConfig``),
the VQ-VAE (``VQConfig``), GRPO (``GRPOConfig``), the decision head's states and fit
(``StatesConfig``, ``FitConfig``) and its scene term (``SceneConfig``), the evaluation and the
oracle (``EvaluateConfig``, ``OracleConfig``). A command-line flag per field (``add_flags``, read
back by ``from_flags``; the help is the field's comment), and a recipe's table checked against the
same fields (``recipe_flags``): a recipe, the command line and the code's defaults describe a run
in one vocabulary. Where one run is the default's (GRPO, the decision head's fit) the defaults are
its. The training stages' settings are the recipe's ``[train]`` (``recipe.train_commands``)."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import types
import typing
from dataclasses import dataclass, field
from typing import Any


@dataclass
class CollectConfig:
    """``training.collect``: the expert's driving logs."""

    out: str = "data/logs"  # the logs' root
    episodes: int = 40  # seeds per scenario, from first_seed on
    first_seed: int = 0
    split: str | None = None  # only the seeds of this split among them
    scenarios: list[str] = field(default_factory=list)  # none: every scenario
    perturb: bool = False  # push the expert off now and then (recovery data)
    push_scale: float = 1.0  # with perturb: push magnitudes times this
    lead_brake: bool = False  # make the car ahead brake now and then
    headway: tuple[float, float] | None = None  # the expert's time gap, s, drawn per episode from this range
    speed_range: tuple[float, float] | None = None  # the expert's speed, m/s, drawn per episode from this range
    workers: int = 0  # processes; 0: one per core


@dataclass
class OffsetsConfig:
    """``training.offsets``: the keep-lane expert's way back from a car carried off its lane."""

    out: str = "data/offsets"  # the logs' root
    episodes: int = 24  # training seeds per scenario
    first_seed: int = 400
    scenarios: list[str] = field(default_factory=list)  # none: every scenario
    seconds: float = 20.0  # of each episode (at most the scenario's)
    every: float = 1.0  # seconds between the copies (a multiple of 0.5)
    max_lateral: float = 1.5  # m off the lane's centre, at most
    max_heading: float = 0.05  # rad off the lane's direction, at most
    workers: int = 0  # processes; 0: one per core


@dataclass
class DaggerConfig:
    """``training.dagger``: a model drives; the expert is forked from where it is."""

    checkpoint: str  # the model that drives
    out: str = "data/dagger"  # the forks' root
    episodes: int = 30  # seeds of the split per scenario
    split: str = "train"  # whose seeds it drives (val: to measure on)
    first_seed: int = 0
    scenarios: list[str] = field(default_factory=list)  # none: every scenario
    seconds: float = 20.0  # of driving per episode (at most the scenario's)
    fork_every: float = 1.0  # seconds between the expert's forks
    fork_off_road: bool = False  # fork also where the car is off the road
    keep_lane: bool = False  # the forks' expert keeps the lane nearest the car (no MOBIL lane change)
    workers: int = 0  # processes; 0: one per core


@dataclass
class VQConfig:
    """``training.vq``: the VQ-VAE on the logs' frames."""

    logs: str = "data/logs"  # the logs whose frames it learns
    run: str = "runs/default"  # the run directory (vq.safetensors, vq_eval.json)
    preset: str = "tiny"  # the model config whose tokenizer it is
    steps: int = 1500
    batch: int = 24  # frames per step
    seed: int = 0


@dataclass
class EvaluateConfig:
    """``training.evaluate``: a checkpoint on a split's logs and closed loop."""

    checkpoint: str = "checkpoints/default"
    logs: str = "data/logs"  # the logs whose scenes of the split are judged
    run: str = "runs/default"  # the training run (its loss curves)
    out: str = "runs/default/eval"  # the report's directory
    every: int = 4  # every k-th frame of each episode as a scene
    limit: int = 400  # scenes at most
    closed_loop_seeds: int = 4  # closed-loop episodes per scenario
    split: str = "test"  # scenes and closed-loop seeds (val: to choose)
    skip: list[str] = field(default_factory=list)  # sections left out
    policies: list[str] = field(default_factory=list)  # the closed loop's; none: every one (model alone: to screen)
    workers: int = 1  # processes for the closed loop's episodes


@dataclass
class RiskConfig:
    """``training.risk``: a counterfactual's risk calibrated on the validation split's logs."""

    checkpoint: str  # a checkpoint with a scene head (ModelConfig.decision_scene_head)
    out: str  # the calibrated checkpoint (its run directory: the parent, with the report)
    logs: str = "data/logs"  # the logs whose val scenes give the counterfactuals
    every: int = 4  # every k-th frame of each episode as a scene
    scenes: int = 160  # scenes at most, spread over the split's episodes
    decisions: int = 8  # the decision vocabulary's trajectories drawn per scene, beside the lateral offsets


@dataclass
class OracleConfig:
    """``training.oracle``: the best decision by the scorer, followed, closed loop."""

    split: str = "val"
    seeds: int = 20  # episodes per scenario
    vocabulary: str = "arcs-15m"  # a path set (ModelConfig.decision_paths) or a JSON file of paths
    by: str = "rank"  # the scorer's ranking: rank or pdms
    preset: str = "tiny"  # the model config whose vocabulary size and camera apply
    workers: int = 1  # processes
    expert: bool = False  # the expert's own drive of the same episodes too
    out: str | None = None  # the JSON report


@dataclass
class GRPOConfig:
    """``training.grpo``: grpo v8 of ``docs/experiments.md``."""

    steps: int = 100  # updates
    states_per_step: int = 6  # states whose groups make one update
    group: int = 8  # G plans per state, under the argmax decision
    temperature: float = 0.0  # 0: the plans of a group differ by their initial noise alone
    rounds: int = 3  # editing rounds of each sampled plan
    clip: float = 0.2  # epsilon
    kl: float = 0.04  # beta
    penalty: float = 0.5  # subtracted per collision and per leaving the drivable area
    normalise: bool = True  # advantages over the group's standard deviation
    inner: int = 4  # updates per sampled batch
    lr: float = 1e-3  # peak learning rate (cosine schedule)
    warmup: int = 5  # steps of linear warm-up
    seed: int = 0  # of the adapters, the sampling and the states drawn
    eval_every: int = 20  # steps between held-out rewards (and saves)
    refresh_every: int = 25  # 0: the given states only
    refresh_episodes: int = 1  # per scenario
    expert: bool = True  # the expert's plan replaces a group's last sample (an off-policy candidate)
    estimator_full: float = 1.0  # share of the estimator's rows with every action token corrupted


@dataclass
class StatesConfig:
    """``training.outcomes states``: a model drives episodes of a split; every replan's state kept."""

    checkpoint: str  # the model that drives
    out: str = "data/outcomes"  # root of the episodes' pickles
    split: str = "train"  # the split whose seeds are driven
    episodes: int = 10  # seeds of the split per scenario
    first_seed: int = 0
    scenarios: list[str] = field(default_factory=list)  # none: every scenario
    seconds: float = 20.0  # of each episode
    beta: float = 0.5  # share of the replans where the oracle's pick is followed
    paths: str = "arcs-8m"  # the oracle's path set
    threads: int = 0  # torch threads; 0: one per core (1 each for runs side by side)


@dataclass
class FitConfig:
    """``training.outcomes fit``: the default's last fit (the path term, from the basis-fitted head)."""

    init: str  # the checkpoint whose head is fitted (its backbone kept)
    out: str  # the fitted checkpoint (its run directory: the parent, with its report)
    states: list[str] = field(default_factory=lambda: ["data/outcomes"])  # roots of recorded states
    paths: str = "arcs-8m"  # the decision vocabulary's path set (ModelConfig.decision_paths)
    tube: float = 0.3  # the decision tube, m/s^2 (ModelConfig.decision_tube_mps2)
    tau: float = 0.05  # the soft targets' temperature
    steps: int = 1200  # Adam steps (the validation states' ``select`` chooses the one kept)
    select: str = "agreement"  # what chooses the step: "agreement" or "score" (outcomes.SELECT)
    objective: str = "ce"  # of a path term's or tower's fit: "ce" or "reward" (decision_heads.OBJECTIVES)
    tie_break: float = 0.01  # the targets' pull toward the expert's path, per metre (outcomes.targets)
    speed_deficit: float = 0.0  # the targets' price per m/s of ending slower than the expert (outcomes.targets)
    lr: float = 1e-3  # learning rate
    basis: int = 10  # basis centres per axis (decision_basis); 0: free rows
    tower: bool = False  # fit a decision tower with the head (training.decision_heads)
    path_head: bool = True  # fit the head's path term (model_core.path_head)
    batch: int = 128  # states per step of a tower's or path term's fit
    cache: str = ""  # the states' encodings and outcomes, per root (state_cache.cache_file); "": the run's directory
    workers: int = 0  # processes that score; 0: one per core


@dataclass
class SceneConfig:
    """``training.scene``: the decision head's scene term (the default's fit)."""

    init: str  # the checkpoint the scene head is added to (every other weight kept)
    out: str  # the checkpoint with the head (its run directory: the parent, with its report)
    states: list[str] = field(default_factory=lambda: ["data/outcomes"])  # roots of recorded states
    steps: int = 2500  # Adam steps (one-cycle schedule)
    lr: float = 1e-3  # the schedule's peak learning rate
    batch: int = 64  # states per step
    layers: int = 4  # the head's 3 x 3 convolutions (ModelConfig.scene_head_layers)
    car_weight: float = 4.0  # the weight of a car's cell in the cars' cross-entropy (its pos_weight)
    cache: str = ""  # the states' encodings and outcomes, per root (state_cache.cache_file); "": the run's directory
    workers: int = 0  # processes that score the outcomes; 0: one per core


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _kind(hint) -> tuple[Any, int | str | None, bool]:
    """A field's type -> (the values' type, nargs (None, '*' for a list, n for an n-tuple), optional)."""
    args = typing.get_args(hint)
    optional = typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args
    if optional:
        hint = next(a for a in args if a is not type(None))
        args = typing.get_args(hint)
    origin = typing.get_origin(hint)
    if origin is list:
        return args[0], "*", optional
    if origin is tuple:
        return args[0], len(args), optional
    return hint, None, optional


def _fields(cls) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls)]


def field_comments(cls) -> dict[str, str]:
    """Each field's comment in the class's source (``name: type = default  # what it is``): the
    flags' help, written once beside the default it explains."""
    out = {}
    for line in inspect.getsource(cls).splitlines():
        if m := re.match(r"\s+(\w+): [^#]*#\s*(.+)$", line):
            out[m.group(1)] = m.group(2).strip()
    return out


def add_flags(ap: argparse.ArgumentParser, cls, choices: dict[str, list] | None = None) -> None:
    """A flag per field of ``cls``: ``--name-with-dashes``, a bool as ``--x`` / ``--no-x``, a list
    field as several values, an n-tuple as n; the default is the field's, a field without one a
    required flag; the help the field's comment (``field_comments``) and its default."""
    comments = field_comments(cls)
    for f, hint in _fields(cls):
        kw: dict[str, Any] = {"choices": (choices or {}).get(f.name), "help": comments.get(f.name, "")}
        if f.default is not dataclasses.MISSING:
            kw["default"] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            kw["default"] = f.default_factory()
        else:
            kw["required"] = True
        if "default" in kw:
            kw["help"] = (kw["help"] + " (default: %(default)s)").strip()
        kind, nargs, _ = _kind(hint)
        if kind is bool:
            ap.add_argument(_flag(f.name), action=argparse.BooleanOptionalAction, **kw)
        else:
            ap.add_argument(_flag(f.name), type=kind, **({"nargs": nargs} if nargs else {}), **kw)


def from_flags(cls, args: argparse.Namespace):
    """The dataclass of ``add_flags``' parsed flags (an n-tuple field as a tuple)."""
    values = {}
    for f, hint in _fields(cls):
        v = getattr(args, f.name)
        values[f.name] = tuple(v) if isinstance(_kind(hint)[1], int) and v is not None else v
    return cls(**values)


def recipe_flags(cls, table: dict, where: str) -> list[str]:
    """A recipe's table -> the command's flags: every key a field of ``cls`` (else an error naming
    the key and ``where`` it is), of the field's type (a list or an n-tuple as a TOML array); only
    the keys given (the rest keep the code's defaults)."""
    fields = dict((f.name, hint) for f, hint in _fields(cls))
    out: list[str] = []
    for key, value in table.items():
        if key not in fields:
            raise ValueError(f"{where}: unknown setting {key!r} (settings: {', '.join(fields)})")
        kind, nargs, _ = _kind(fields[key])
        if kind is bool:
            if not isinstance(value, bool):
                raise ValueError(f"{where}: {key} must be true or false")
            out.append(_flag(key) if value else "--no-" + key.replace("_", "-"))
            continue
        if nargs is None and isinstance(value, list) or nargs is not None and not isinstance(value, list):
            raise ValueError(f"{where}: {key} must be {'one value' if nargs is None else 'a list'}")
        values = value if nargs is not None else [value]
        if isinstance(nargs, int) and len(values) != nargs:
            raise ValueError(f"{where}: {key} must hold {nargs} values, not {len(values)}")
        for v in values:
            if isinstance(v, bool) or not isinstance(v, kind if kind is not float else (int, float)):
                raise ValueError(f"{where}: {key} must be of type {kind.__name__}, not {type(v).__name__}")
        out += [_flag(key), *[f"{v:g}" if isinstance(v, float) else str(v) for v in values]]
    return out
