"""The evaluation's scenes: the clean logged scenes of a split, as engine scenes, planned in batches."""

from __future__ import annotations

import numpy as np

from model_core import PlanOptions, Scene

from .log_format import Episode, episodes, scene_at


def test_scenes(engine, logs: str, split: str, every: int, limit: int | None):
    cfg = engine.cfg
    out = []
    for p in episodes(logs, split):
        ep = Episode.load(p)
        if ep.meta.get("perturbed"):  # recovery data for training; the test is clean driving
            continue
        for f in range(0, len(ep.frame_steps), every):
            rec = scene_at(
                ep,
                f,
                cfg.n_context_frames,
                round(cfg.future_frame_interval_s / 0.5),
                cfg.n_future_frames,
                cfg.n_action_tokens,
            )
            if rec is not None:
                out.append((ep, rec))
    if limit is not None and len(out) > limit:
        pick = np.random.default_rng(0).choice(len(out), limit, replace=False)
        out = [out[i] for i in sorted(pick)]
    return out


def to_scene(ep: Episode, rec) -> Scene:
    return Scene(
        velocity=tuple(rec.velocity),
        acceleration=tuple(rec.acceleration),
        yaw_rate=rec.yaw_rate,
        command=rec.command,
        frames=ep.frames[rec.context_frames],
    )


def plan_all(engine, scenes, options: PlanOptions, batch: int = 32) -> list:
    out = []
    for i in range(0, len(scenes), batch):
        out.extend(engine.plan(scenes[i : i + batch], options))
    return out
