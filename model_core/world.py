"""The world model's calls (``WorldActionModel.imagine`` and ``.surprise`` delegate here):
action-conditioned future frames and counterfactual surprise, both one rollout of the future
visual block over the world context's cache, expanded over a request's action sequences.
Functions of ``runs.ModelRuns`` (the model, its layouts, the runs against the cache); a call's own
plan is ``policy.plan``'s."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import torch
from torch import Tensor

from . import inputs, policy
from .calls import (
    Abandoned,
    Actions,
    Cancelled,
    EditOptions,
    ImagineResult,
    InputError,
    LateralShift,
    PlanOptions,
    Scene,
    SurpriseResult,
    checked_options,
    finite,
    per_request,
)
from .editing import edit, edit_groups
from .layouts import Kind
from .path_head import frame_grid
from .risk import risk, risk_features
from .runs import ModelRuns
from .runtime import generator
from .scene_head import Judgement, judge


def action_payload(
    runs: ModelRuns, where: str, a: Actions | None, req: int, ctx, plans: dict[int, Tensor]
) -> tuple[Tensor, Tensor]:
    """Soft action tokens (ids (40, 4), weights (40, 4)) on the device; None = the own plan."""
    if a is None:
        ids, w = runs.tokenizer.soft_labels(plans[req])
    else:
        ids, w = inputs.action_tokens(runs, where, a, ctx.velocity[req])
    return ids.to(runs.device), w.to(runs.device)


def token_poses(runs: ModelRuns, tokens: tuple[Tensor, Tensor], velocity: Tensor) -> Tensor:
    """(40, 3) the trajectory of soft action tokens (ids, weights): their expected accelerations
    integrated from ``velocity``, float64 on the CPU."""
    ids, w = tokens
    dense = torch.zeros(ids.shape[0], runs.cfg.action_vocab, dtype=torch.float64)
    dense.scatter_add_(-1, ids.cpu(), w.cpu().double())
    return runs.tokenizer.integrate(runs.tokenizer.expectation(dense)[None], velocity.cpu()[None])[0]


def shifted(runs: ModelRuns, where: str, factual: tuple[Tensor, Tensor], offset_m: float, velocity: Tensor):
    """Soft tokens of the factual trajectory shifted sideways by ``offset_m``."""
    offset = finite(offset_m, f"{where}.offset_m")
    poses = token_poses(runs, factual, velocity).numpy()
    si, sw = runs.tokenizer.encode(runs.tokenizer.shift_laterally(poses, offset), velocity.numpy())
    return si.to(runs.device), sw.to(runs.device)


def judged(runs: ModelRuns, ctx, rows: list[list[tuple[Tensor, Tensor]]]) -> list[tuple[Judgement | None, Tensor]]:
    """Per scene, the scene term's judgement (``scene_head.judge``) of its rows' trajectories
    (``rows[i]``: soft action tokens; None without a scene head) and each row's mean distance from
    row 0's (the factual) over the 4 s, m."""
    poses = [torch.stack([token_poses(runs, t, ctx.velocity[i]) for t in seqs]) for i, seqs in enumerate(rows)]
    distance = [(p[:, :, :2] - p[:1, :, :2]).norm(dim=-1).mean(-1) for p in poses]
    head = runs.model.scene_head
    if head is None:
        return [(None, d) for d in distance]
    L = runs.policy_layout
    frames = frame_grid(runs.cfg, runs.segment_embeds(L, ctx), L.starts["frames"])
    speeds = ctx.velocity.double().norm(dim=-1).float()
    reading = head.read(frames, speeds.to(runs.device))
    return [
        (judge(runs.cfg, reading.rows(slice(i, i + 1)), p[None].to(runs.device)), d)
        for i, (p, d) in enumerate(zip(poses, distance, strict=True))
    ]


def own_plans(runs: ModelRuns, scenes: list[Scene], need: list[int], seed_of, cancelled=None) -> dict[int, Tensor]:
    if not need:
        return {}
    res = policy.plan(
        runs, [scenes[i] for i in need], [PlanOptions(seed=seed_of(i)) for i in need], cancelled=cancelled
    )
    return {i: torch.from_numpy(r.samples[0].accelerations) for i, r in zip(need, res, strict=True)}


def rollout(
    runs: ModelRuns,
    ctx,
    rows: Tensor,
    ids: Tensor,
    ws: Tensor,
    opts: list[EditOptions],
    noise_keys: list[tuple],
    cancelled: Cancelled | None = None,
):
    """Prefill the world context once per request, expand over ``rows`` (row j belongs to
    request ``rows[j]``), append the clean action blocks and edit the future visual block with
    each request's options. Returns (tokens, committed probs, stats). The rows run in passes of
    at most ``runs.pass_rows`` (a heavy surprise's KV cache and activations are then those of
    one pass, and ``cancelled()`` is also asked between passes); a row's answer does not depend
    on its pass (its noise is its own, the world model's edits draw no random candidates)."""
    L, cfg = runs.world_layout, runs.cfg
    context, _ = runs.prefill(L, runs.segment_embeds(L, ctx), "nav")
    n = cfg.n_future_frames * cfg.tokens_per_frame
    init = torch.stack([torch.randint(0, cfg.codebook_size, (n,), generator=generator(*k)) for k in noise_keys])
    R = len(rows)
    size = R if runs.pass_rows is None else runs.pass_rows
    tokens, committed, stats = [], [], []
    for start in range(0, R, size):
        part = slice(start, min(start + size, R))
        if start and cancelled is not None and cancelled():
            raise Abandoned()
        cache = context.select(rows[part])
        runs.run(L, runs.model.embed(Kind.ACTION, (ids[part], ws[part])), "actions", "actions", cache)

        def step(tok: Tensor, cache=cache) -> Tensor:
            h = runs.run(L, runs.model.embed(Kind.VISION, tok), "future", "future", cache)
            return runs.probs(runs.model.vision_head, h)

        groups = edit_groups(rows[part].tolist(), opts, runs.device)
        t, c, st = edit(step, init[part].to(runs.device), groups, cancelled)
        tokens.append(t)
        committed.append(c)
        stats += st
    return torch.cat(tokens), torch.cat(committed), stats


def imagine(
    runs: ModelRuns,
    scenes: list[Scene],
    actions: list[Actions | None],
    options=None,
    decode: bool = True,
    cancelled: Cancelled | None = None,
) -> list[ImagineResult]:
    """Action-conditioned future frames: p(V_future | C, A). ``actions[i]`` None means the
    model's own plan (default plan options, the request's seed). The future block starts
    from seeded uniform noise and is edited for ``rounds`` rounds; ``decode`` also returns
    the frames as uint8 RGB through the VQ decoder."""
    if len(actions) != len(scenes):
        raise InputError("actions", f"one action sequence per scene: {len(scenes)} scenes, {len(actions)} actions")
    opts = per_request(options, len(scenes), EditOptions)
    ctx = runs.context(scenes)
    opts = [checked_options(f"options[{i}]", o, runs.cfg) for i, o in enumerate(opts)]
    with torch.inference_mode():
        rows = torch.arange(len(scenes), device=runs.device)
        need = [i for i, a in enumerate(actions) if a is None]
        plans = own_plans(runs, scenes, need, lambda i: opts[i].seed, cancelled)
        pay = [action_payload(runs, f"actions[{i}]", a, i, ctx, plans) for i, a in enumerate(actions)]
        ids, ws = torch.stack([p[0] for p in pay]), torch.stack([p[1] for p in pay])
        keys = [(o.seed, "imagine-noise") for o in opts]
        tokens, _, stats = rollout(runs, ctx, rows, ids, ws, opts, keys, cancelled)
        frames = None
        if decode:
            F, N = runs.cfg.n_future_frames, runs.cfg.tokens_per_frame
            frames = runs.model.vq.decode(tokens.reshape(-1, N)).reshape(
                len(scenes), F, runs.cfg.image_height, runs.cfg.image_width, 3
            )
    out = []
    for i in range(len(scenes)):
        nearest = ids[i].gather(-1, ws[i].argmax(-1, keepdim=True)).squeeze(-1)
        out.append(
            ImagineResult(
                future_tokens=tokens[i].reshape(runs.cfg.n_future_frames, -1).cpu().numpy(),
                frames=None if frames is None else frames[i].numpy(),
                rounds=stats[i],
                action_tokens=nearest.cpu().numpy(),
            )
        )
    return out


def surprise(
    runs: ModelRuns,
    scenes: list[Scene],
    factual: list[Actions | None],
    counterfactuals: list[list[Actions | LateralShift]],
    options=None,
    pixel_l1: bool = False,
    cancelled: Cancelled | None = None,
) -> list[SurpriseResult]:
    """Surprise of counterfactual action sequences, S = KL(p(V_future | A, C) || p(V_future | A~, C)).

    Precisely: for each request one seeded uniform-noise future visual block V~ is drawn; the
    factual actions A and every counterfactual A~ each condition an edit of that same block
    over the shared context cache for ``rounds`` rounds (default 1: the one-step predictions
    from V~). At every future visual position the final committed distributions are compared
    with KL(p_A || p_A~) in nats (fp32); a frame's surprise is the mean over its tokens and
    the overall surprise the mean over frames. S(A, A) = 0 exactly (identical sequences share
    one computation), S >= 0, and it is deterministic for a seed and independent of batch.
    ``pixel_l1`` adds the mean absolute difference of the decoded futures, in [0, 1].
    ``factual[i]`` None means the model's own plan; a ``LateralShift`` counterfactual is the
    factual trajectory moved sideways. Each counterfactual also gets its trajectory's mean distance
    from the factual one (as conditioned on), with a scene head the scene term's check of it
    (``scene_head.judge``), and where the checkpoint is calibrated its risk (``risk``).
    """
    if len(factual) != len(scenes) or len(counterfactuals) != len(scenes):
        raise InputError("factual", "one factual sequence and one list of counterfactuals per scene")
    opts = per_request(options, len(scenes), EditOptions)
    ctx = runs.context(scenes)
    opts = [checked_options(f"options[{i}]", o, runs.cfg) for i, o in enumerate(opts)]
    for i, cfs in enumerate(counterfactuals):
        if not cfs:
            raise InputError(f"counterfactuals[{i}]", "at least one counterfactual is required")
    with torch.inference_mode():
        need = [i for i, a in enumerate(factual) if a is None]
        plans = own_plans(runs, scenes, need, lambda i: opts[i].seed, cancelled)
        # unique action sequences per request: row 0 of each request is the factual
        row_req: list[int] = []
        ids_rows, ws_rows = [], []
        alias: list[list[int]] = []  # per request, per counterfactual: its row
        unique: list[list[tuple[Tensor, Tensor]]] = []  # per request, its rows' soft tokens
        for i in range(len(scenes)):
            seqs = [action_payload(runs, f"factual[{i}]", factual[i], i, ctx, plans)]
            unique.append(seqs)
            alias.append([])
            for k, a in enumerate(counterfactuals[i]):
                if isinstance(a, LateralShift):
                    ci, cw = shifted(runs, f"counterfactuals[{i}][{k}]", seqs[0], a.offset_m, ctx.velocity[i])
                else:
                    ci, cw = action_payload(runs, f"counterfactuals[{i}][{k}]", a, i, ctx, plans)
                found = next(
                    (j for j, (si, sw) in enumerate(seqs) if torch.equal(si, ci) and torch.equal(sw, cw)), None
                )
                if found is None:
                    seqs.append((ci, cw))
                    found = len(seqs) - 1
                alias[i].append(found)
            row_req += [i] * len(seqs)
            ids_rows += [si for si, _ in seqs]
            ws_rows += [sw for _, sw in seqs]
        rows = torch.tensor(row_req, device=runs.device)
        first_row = [row_req.index(i) for i in range(len(scenes))]
        # rows of one request share its options and its noise
        tokens, committed, _ = rollout(
            runs,
            ctx,
            rows,
            torch.stack(ids_rows),
            torch.stack(ws_rows),
            opts,
            [(opts[r].seed, "surprise-noise") for r in row_req],
            cancelled,
        )
        F, N = runs.cfg.n_future_frames, runs.cfg.tokens_per_frame
        logp = committed.clamp_min(1e-30).log()
        images = None
        if pixel_l1:
            images = runs.model.vq.decode(tokens.reshape(-1, N)).reshape(len(row_req), F, -1).float()
        judgements = judged(runs, ctx, unique)
        results = []
        for i in range(len(scenes)):
            f = first_row[i]
            per_frame, l1 = [], []
            for k in alias[i]:
                j = f + k
                if k == 0:
                    kl = torch.zeros(F)
                else:
                    kl = (committed[f] * (logp[f] - logp[j])).sum(-1).clamp_min(0).view(F, N).mean(-1).cpu()
                per_frame.append(kl)
                if images is not None:
                    l1.append(float((images[f] - images[j]).abs().mean() / 255.0))
            pf = torch.stack(per_frame).double().numpy()
            result = SurpriseResult(pf, pf.mean(-1), np.array(l1) if images is not None else None)
            j, distance = judgements[i]
            distance = distance[alias[i]]
            result.distance_m = distance.numpy()
            if j is not None:
                j = j.columns(alias[i])
                result.scene = {c.name: getattr(j, c.name)[0].double().cpu().numpy() for c in fields(j)}
                if runs.cfg.risk_weights:
                    features = risk_features(j, torch.from_numpy(result.overall), distance)
                    result.risk = risk(runs.cfg.risk_weights, features).numpy()
            results.append(result)
    return results
