"""GRPO's states (``training.grpo``): scenes to plan from, each with the scorer's view of its next
4 s and the expert's plan there.

Closed-loop states come from ``dagger``'s fork logs: the model drives a training seed and every
second the simulator is forked; the fork's scene (context frames, ego motion, command) is the
state, and the expert driving the copy on for 4 s (the other cars driving on as they do) gives the
scorer's future: the other cars' boxes, the drivable raster and the expert's path, against which
progress is measured. That path, as action tokens, is the expert's plan (``State.expert``), which
``--expert`` puts among a group's candidates. Logged scenes can be states too.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model_core import Scene, WorldActionModel

from .. import dagger
from ..log_format import Episode, SceneRecord, episodes, scene_at, split_seeds
from ..scoring import ScoringScene
from ..sim.driver import resized
from ..sim.env import SCENARIOS
from ..sim.record import log_meta


@dataclass
class State:
    """A scene to plan from, with the scorer's view of its next 4 s."""

    name: str
    scene: Scene  # frame tokens
    scoring: ScoringScene
    velocity: np.ndarray  # (2,) m/s, ego frame
    expert: np.ndarray | None = None  # (40,) action tokens of the expert's path (``expert_tokens``)
    sim: bytes | None = None  # the simulator at the state (``sim.rollout.snapshot``), for forks that kept one


def expert_tokens(engine: WorldActionModel, rec: SceneRecord) -> np.ndarray:
    """The action tokens (40,) nearest the record's future (the expert's path): its accelerations
    within the grid (``trajectory_to_accelerations``), rounded with the error carried on
    (``hard_ids``)."""
    tok = engine.tokenizer
    return tok.hard_ids(tok.trajectory_to_accelerations(rec.future, rec.velocity))


def state_from_record(engine: WorldActionModel, ep: Episode, rec: SceneRecord, sim: bytes | None = None) -> State:
    """Frames tokenised one at a time, as the closed loop does (``sim.driver.ModelDriver``)."""
    frames = resized(ep.frames[rec.context_frames], engine.cfg)
    tokens = np.concatenate([engine.encode_frames(f[None]) for f in frames])
    scene = Scene(
        velocity=tuple(rec.velocity),
        acceleration=tuple(rec.acceleration),
        yaw_rate=rec.yaw_rate,
        command=rec.command,
        frame_tokens=tokens,
    )
    return State(
        f"{rec.episode}@{rec.frame}",
        scene,
        ScoringScene.from_record(rec),
        np.asarray(rec.velocity),
        expert_tokens(engine, rec),
        sim,
    )


def fork_states(engine: WorldActionModel, root: str | Path) -> list[State]:
    """One state per fork log under ``root`` (``dagger``'s layout): the scene where the expert
    takes over, with the fork's snapshot of the simulator where it kept one."""
    out = []
    for path in sorted(Path(root).glob("*/*.npz")):
        if (rec := _first_record(ep := Episode.load(path), engine.cfg)) is not None:
            with np.load(path, allow_pickle=False) as z:
                sim = z["sim"].tobytes() if "sim" in z else None
            out.append(state_from_record(engine, ep, rec, sim))
    return out


def log_states(engine: WorldActionModel, root: str | Path, split: str = "train", every: int = 4) -> list[State]:
    """Every ``every``-th scene of the clean logs of a split."""
    out = []
    for path in episodes(root, split):
        ep = Episode.load(path)
        if ep.meta.get("perturbed"):
            continue
        for f in range(0, len(ep.frame_steps), every):
            if (rec := _record(ep, f, engine.cfg)) is not None:
                out.append(state_from_record(engine, ep, rec))
    return out


def _record(ep: Episode, f: int, cfg) -> SceneRecord | None:
    every = round(cfg.future_frame_interval_s / 0.5)
    return scene_at(ep, f, cfg.n_context_frames, every, cfg.n_future_frames, cfg.n_action_tokens)


def _first_record(ep: Episode, cfg) -> SceneRecord | None:
    """A fork's scene: its first with a history and a future of the expert's."""
    return next((r for f in range(len(ep.frame_steps)) if (r := _record(ep, f, cfg)) is not None), None)


def refresh_states(engine: WorldActionModel, round_: int, episodes_per_scenario: int) -> list[State]:
    """The current policy drives new training seeds in every scenario (``dagger.run_episode``,
    a fork every second); its forks as states."""
    out = []
    seeds = split_seeds("train", episodes_per_scenario, 5000 + 100 * round_)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for sc in SCENARIOS:
            for seed in seeds:
                forks, _ = dagger.run_episode(engine, sc, seed, 20.0, 1.0)
                out += [s for fork in forks if (s := state_from_fork(engine, sc, seed, fork)) is not None]
    return out


def state_from_fork(engine: WorldActionModel, scenario: str, seed: int, fork: dict) -> State | None:
    """A ``ForkRecorder`` fork (in memory) as a state, with its snapshot of the simulator."""
    log = {k: v for k, v in fork.items() if k not in ("step", "sim")}
    ep = Episode(Path(f"{scenario}-{seed:05d}"), log_meta(scenario, seed), **log)
    rec = _first_record(ep, engine.cfg)
    return None if rec is None else state_from_record(engine, ep, rec, fork["sim"].tobytes())


class Refreshes:
    """The states each on-policy refresh brought (``refresh_states``), kept in
    ``<run>/grpo_refreshed.pkl`` as they are made: a resumed run rebuilds the pool it had (those
    refreshes drove the policy of their moment, which it no longer has) and drives none again.
    Refresh ``r`` comes at step ``after + r * every``."""

    def __init__(self, run: Path, resumed: bool, every: int, after: int = 0) -> None:
        self.path, self.every, self.after = run / "grpo_refreshed.pkl", every, after
        self.rounds: dict[int, list[State]] = {}
        if resumed and self.path.exists():
            with self.path.open("rb") as f:
                self.rounds = pickle.load(f)
        else:  # a fresh run drops an earlier run's, which a resume before its first refresh would read
            self.path.unlink(missing_ok=True)

    def round_at(self, step: int) -> int | None:
        """The refresh due at this step, if any."""
        due = self.every > 0 and step >= self.after and (step - self.after) % self.every == 0
        return (step - self.after) // self.every if due else None

    def apply(self, pool: list[State], round_: int, make: Callable[[], list[State]] | None = None) -> list[State]:
        """The pool after refresh ``round_``: its oldest states replaced by the round's, made by
        ``make()`` unless already kept (without ``make`` a round not kept leaves the pool as it is)."""
        if round_ not in self.rounds:
            if make is None:
                print(f"refresh {round_} of the resumed run was not kept: the pool goes on without it")
                return pool
            self.rounds[round_] = make()
            with self.path.open("wb") as f:
                pickle.dump(self.rounds, f)
        new = self.rounds[round_]
        return pool[len(new) :] + new

    def replay(self, pool: list[State], step: int) -> list[State]:
        """The pool as the refreshes before ``step`` left it (a resumed run's)."""
        for s in range(step):
            if (r := self.round_at(s)) is not None:
                pool = self.apply(pool, r)
        return pool
