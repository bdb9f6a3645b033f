"""The recorded states of ``training.outcomes states`` (one pickle per episode, under a root per
round) and what the fits compute of them once, kept on disk per root and split (``cache_file``):
the decision query's states and the context frames' token grids (``cached_encodings``), and every
decision's outcomes (``outcomes.cached_outcomes``). A fit over more roots computes only the new
root's, and a fit from a model that differs in a head only encodes none (``backbone_digest``).
"""

from __future__ import annotations

import hashlib
import pickle
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor

from model_core import WorldActionModel

from .decision_heads import encodings
from .grpo.states import State

# the heads that read the states' encodings (``decision_heads.encodings``) and take no part in them:
# a fit's or another head's weights there leave a cache of the encodings valid (``backbone_digest``)
ENCODING_READERS = (
    "decision_head", "path_head", "scene_head", "vision_head", "action_head", "pos_x_head", "pos_y_head", "special_head"
)  # fmt: skip


def load_states(root: str | Path, split: str) -> list[State]:
    out: list[State] = []
    for path in sorted((Path(root) / split).glob("*.pkl")):
        with path.open("rb") as f:
            out += pickle.load(f)["states"]
    return out


def states_by_root(roots: list[str], split: str) -> dict[str, list[State]]:
    """The states of a split under each root (``load_states``); none at all is an error naming where."""
    by_root = {root: load_states(root, split) for root in roots}
    if not any(by_root.values()):
        raise SystemExit(f"no states under {', '.join(str(Path(r) / split) for r in roots)}")
    return by_root


def joined(by_root: dict[str, list[State]]) -> list[State]:
    """Every root's states (``states_by_root``), in the roots' order."""
    return [s for states in by_root.values() for s in states]


def backbone_digest(engine: WorldActionModel) -> str:
    """A digest of the weights the states' encodings depend on: all but ``ENCODING_READERS``'."""
    h = hashlib.sha1()
    for name, p in sorted(engine.model.state_dict().items()):
        if name.split(".")[0] not in ENCODING_READERS:
            h.update(name.encode())
            h.update(p.detach().float().cpu().numpy().tobytes())
    return h.hexdigest()


def cache_file(cache: Path, kind: str, root: str, split: str) -> Path:
    """Where ``kind`` ("encodings", "outcomes") of a root's states of a split are kept in ``cache``."""
    return cache / f"{kind}-{str(Path(root)).strip('/').replace('/', '+')}-{split}.pt"


def cached(
    cache: Path, kind: str, by_root: dict[str, list[State]], split: str, key: dict, compute: Callable[[list], dict]
) -> list[dict]:
    """For each root's states of ``by_root`` (``states_by_root``; the roots without any left out),
    ``compute(states)`` (a dict of arrays), kept in ``cache`` (``cache_file``) under ``key`` and the
    states' names, and read back where both are the same."""
    out = []
    for root, states in by_root.items():
        if not states:
            continue
        path = cache_file(cache, kind, root, split)
        full = {**key, "states": [s.name for s in states]}
        if path.exists() and (kept := torch.load(path, weights_only=False))["key"] == full:
            out.append(kept)
            continue
        t0 = time.perf_counter()
        kept = {"key": full, **compute(states)}
        print(f"{root} {split}: {len(states)} states' {kind} in {time.perf_counter() - t0:.0f} s", flush=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(kept, path)
        out.append(kept)
    return out


def cached_encodings(
    engine: WorldActionModel, by_root: dict[str, list[State]], split: str, weights: str, cache: Path
) -> tuple[Tensor, Tensor]:
    """``decision_heads.encodings`` of every root's states, in their order, each root's kept in
    ``cache`` (``cached``) for the same weights (``weights``: the engine's ``backbone_digest``): a
    fit again, with other settings, other roots beside, or from a model that differs in a head
    only, encodes none of them again."""

    def compute(states: list[State]) -> dict:
        H, frames = encodings(engine, states)
        return {"H": H, "frames": frames}

    parts = cached(cache, "encodings", by_root, split, {"weights": weights}, compute)
    return torch.cat([p["H"] for p in parts]), torch.cat([p["frames"] for p in parts])
