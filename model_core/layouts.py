"""Token sequences, MRoPE positions and attention masks for the three modes (paper 3.1).

Every sequence is a list of typed ``Segment``s; ``Layout.mask()`` is the one place a boolean
attention mask is built (True = the row's token may attend to the column's token).

- policy:       [task][frames][ego][nav][decision_query] -> D_t [decision][actions]
                context causal; the action block is bidirectional within itself.
- world:        [task][frames][ego][nav][actions clean, causal][future frames, bidirectional]
- world-policy: [task][frames][ego][nav][A_1 V_1 ... A_H V_H], block-causal along the horizon.
                With ``dual=True`` (training) clean blocks come first and a noisy copy of each
                block follows; a noisy block sees the context, the clean blocks before it and
                (for V_h) the clean A_h, never its own clean target.

Positions follow Qwen2-VL's ``get_rope_index``: 1-D tokens get t=h=w=running index; an image
segment of F frames on a (gh, gw) grid gets (base+f, base+row, base+col) and the index continues
at base + max(F, gh, gw). A noisy block reuses the positions of its clean twin.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import torch
from torch import Tensor

from .config import ModelConfig


class Kind(IntEnum):
    SPECIAL = 0
    VISION = 1
    ACTION = 2
    DECISION = 3
    EGO = 4


class Special(IntEnum):
    TASK_POLICY = 0
    TASK_WORLD = 1
    TASK_WORLD_POLICY = 2
    DECISION_QUERY = 3
    NAV_LEFT = 4
    NAV_STRAIGHT = 5
    NAV_RIGHT = 6
    NAV_UNKNOWN = 7


N_SPECIAL = len(Special)
# NAVSIM's driving-command order
NAV_COMMANDS = ("left", "straight", "right", "unknown")


def nav_token(command: str) -> int:
    if command not in NAV_COMMANDS:
        raise ValueError(f"navigation command must be one of {NAV_COMMANDS}, got {command!r}")
    return int(Special.NAV_LEFT) + NAV_COMMANDS.index(command)


@dataclass(frozen=True)
class Segment:
    name: str
    kind: Kind
    length: int
    frames: int = 0  # image segments: number of frames on the config's token grid
    bidirectional: bool = False  # within the segment; otherwise causal
    sees: tuple[str, ...] | None = None  # earlier segments visible; None = all earlier ones
    position_of: str | None = None  # reuse another segment's positions (noisy twin of a clean block)


class Layout:
    def __init__(self, cfg: ModelConfig, mode: str, segments: list[Segment]) -> None:
        names = [s.name for s in segments]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate segment names in {names}")
        self.cfg, self.mode, self.segments = cfg, mode, segments
        self.starts: dict[str, int] = {}
        pos = 0
        for s in segments:
            self.starts[s.name] = pos
            pos += s.length
        self.length = pos
        self._positions: Tensor | None = None
        self._mask: Tensor | None = None

    def segment(self, name: str) -> Segment:
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(name)

    def span(self, name: str) -> slice:
        start = self.starts[name]
        return slice(start, start + self.segment(name).length)

    def end_of(self, name: str) -> int:
        return self.span(name).stop

    def positions(self) -> Tensor:
        """(3, T) long: the (t, h, w) MRoPE index of every token."""
        if self._positions is not None:
            return self._positions
        gh, gw = self.cfg.grid_hw
        out = torch.zeros(3, self.length, dtype=torch.long)
        by_name: dict[str, Tensor] = {}
        nxt = 0
        for s in self.segments:
            sl = self.span(s.name)
            if s.position_of is not None:
                out[:, sl] = by_name[s.position_of]
            elif s.kind == Kind.VISION:
                f, r, c = torch.meshgrid(torch.arange(s.frames), torch.arange(gh), torch.arange(gw), indexing="ij")
                out[:, sl] = nxt + torch.stack([f.flatten(), r.flatten(), c.flatten()])
                nxt += max(s.frames, gh, gw)
            else:
                out[:, sl] = nxt + torch.arange(s.length)
                nxt += s.length
            by_name[s.name] = out[:, sl]
        self._positions = out
        return out

    def mask(self) -> Tensor:
        """(T, T) bool, True = row may attend to column."""
        if self._mask is not None:
            return self._mask
        m = torch.zeros(self.length, self.length, dtype=torch.bool)
        for i, s in enumerate(self.segments):
            rows = self.span(s.name)
            earlier = self.segments[:i]
            visible = earlier if s.sees is None else [e for e in earlier if e.name in s.sees]
            if s.sees is not None:
                unknown = set(s.sees) - {e.name for e in earlier}
                if unknown:
                    raise ValueError(f"segment {s.name!r} sees {sorted(unknown)}, which do not come before it")
            for e in visible:
                m[rows, self.span(e.name)] = True
            if s.bidirectional:
                m[rows, rows] = True
            else:
                m[rows, rows] = torch.ones(s.length, s.length, dtype=torch.bool).tril()
        self._mask = m
        return m

    def block_mask(self, name: str) -> Tensor | None:
        """Rows of one segment over the keys up to its end, or None where every key is visible."""
        sl = self.span(name)
        rows = self.mask()[sl, : sl.stop]
        return None if bool(rows.all()) else rows


def _context(cfg: ModelConfig) -> list[Segment]:
    return [
        Segment("task", Kind.SPECIAL, 1),
        Segment("frames", Kind.VISION, cfg.n_context_frames * cfg.tokens_per_frame, frames=cfg.n_context_frames),
        Segment("ego", Kind.EGO, 1),
        Segment("nav", Kind.SPECIAL, 1),
    ]


def policy_layout(cfg: ModelConfig, causal_actions: bool = False) -> Layout:
    """``causal_actions`` gives the autoregressive baseline's mask over the action block."""
    return Layout(
        cfg,
        "policy",
        _context(cfg)
        + [
            Segment("decision_query", Kind.SPECIAL, 1),
            Segment("decision", Kind.DECISION, 1),
            Segment("actions", Kind.ACTION, cfg.n_action_tokens, bidirectional=not causal_actions),
        ],
    )


def world_layout(cfg: ModelConfig) -> Layout:
    return Layout(
        cfg,
        "world",
        _context(cfg)
        + [
            Segment("actions", Kind.ACTION, cfg.n_action_tokens),
            Segment(
                "future",
                Kind.VISION,
                cfg.n_future_frames * cfg.tokens_per_frame,
                frames=cfg.n_future_frames,
                bidirectional=True,
            ),
        ],
    )


def world_policy_layout(cfg: ModelConfig, dual: bool = True) -> Layout:
    """Interleaved [A_1 V_1 ... A_H V_H]; H = n_future_frames, A_h = actions_per_frame tokens."""
    H, na, nv = cfg.n_future_frames, cfg.actions_per_frame, cfg.tokens_per_frame
    context = _context(cfg)
    ctx_names = tuple(s.name for s in context)
    segs = list(context)
    # clean (teacher-forced) blocks, block-causal: each sees the context and all earlier blocks
    for h in range(H):
        segs.append(Segment(f"A{h}", Kind.ACTION, na, bidirectional=True))
        segs.append(Segment(f"V{h}", Kind.VISION, nv, frames=1, bidirectional=True))
    if dual:
        for h in range(H):
            history = ctx_names + tuple(n for j in range(h) for n in (f"A{j}", f"V{j}"))
            segs.append(Segment(f"noisy_A{h}", Kind.ACTION, na, bidirectional=True, sees=history, position_of=f"A{h}"))
            segs.append(
                Segment(
                    f"noisy_V{h}",
                    Kind.VISION,
                    nv,
                    frames=1,
                    bidirectional=True,
                    sees=history + (f"A{h}",),
                    position_of=f"V{h}",
                )
            )
    return Layout(cfg, "world_policy", segs)


TASK_TOKEN = {"policy": Special.TASK_POLICY, "world": Special.TASK_WORLD, "world_policy": Special.TASK_WORLD_POLICY}
LAYOUTS = {"policy": policy_layout, "world": world_layout, "world_policy": world_policy_layout}
