"""The policy's call (``WorldActionModel.plan`` delegates here): the hierarchical decision, then
the 40 action tokens edited in parallel from seeded noise, decoded into a trajectory. With a
decision tube (``ModelConfig.decision_tube_mps2``) the noise and every edit stay within that many
m/s^2 of the decision's own controls, so that the plan follows the decision it reports.
Functions of ``runs.ModelRuns`` (the model, its layouts, the runs against the cache)."""

from __future__ import annotations

import torch
from torch import Tensor

from schedulers.base import normalized_entropy

from .calls import Cancelled, PlanOptions, PlanResult, PlanSample, Scene, checked_options, per_request
from .editing import edit, edit_groups
from .inputs import Context
from .layouts import Kind, Layout, Special
from .path_head import decision_poses, frame_grid, path_points
from .runs import ModelRuns
from .runtime import generator
from .transformer import ContextKV, KVCache

TOPK_DECISIONS = 5  # the most probable decisions every answer reports


def decision_prefix(
    runs: ModelRuns, L: Layout, ctx: Context, use_cache: bool = True
) -> tuple[Tensor, KVCache | None, Tensor]:
    """The policy prefix [task, frames, ego, nav, decision query] of layout ``L`` and the decision
    head on it (with its path and scene terms where the model has them, ``path_head``,
    ``scene_head``): (prefix embeddings,
    its KV cache or None, p(D | C) (B, n_decisions) fp32)."""
    x_ctx, cache, h = decision_hidden(runs, L, ctx, use_cache)
    logits = runs.model.logits(runs.model.decision_head, h)
    m = runs.model
    if m.path_head is not None or m.scene_head is not None:
        speeds = ctx.velocity.double().norm(dim=-1)
        poses = decision_poses(runs.decisions, speeds.tolist())
        frames = frame_grid(runs.cfg, x_ctx, L.starts["frames"])
        if m.path_head is not None:
            logits = logits + m.path_head(frames, path_points(poses).to(runs.device))
        if m.scene_head is not None:
            logits = logits + m.scene_head(frames, speeds.float().to(runs.device), poses.to(runs.device))
    return x_ctx, cache, torch.softmax(logits, dim=-1)


def decision_hidden(
    runs: ModelRuns, L: Layout, ctx: Context, use_cache: bool = True
) -> tuple[Tensor, KVCache | None, Tensor]:
    """``decision_prefix`` before the head: (prefix embeddings, KV cache or None, the decision
    query's hidden state (B, d): the tower's where the model has one)."""
    B = ctx.nav.shape[0]
    x_ctx = torch.cat([runs.segment_embeds(L, ctx), runs.special(B, Special.DECISION_QUERY)], dim=1)
    tower = runs.model.decision_tower is not None
    cache = None
    if use_cache or tower:  # the tower reads the context's keys and values
        cache, h = runs.prefill(L, x_ctx, "decision_query")
    else:
        h = runs.run(L, x_ctx, "task", "decision_query", None)
    query = h[:, -1]
    if tower:
        q = L.starts["decision_query"]
        pos = L.positions()[:, q : x_ctx.shape[1]].to(runs.device)
        query = runs.model.tower_hidden(x_ctx[:, q:], pos, ContextKV(cache, q))[:, -1]
    return x_ctx, cache if use_cache else None, query


def plan(
    runs: ModelRuns,
    scenes: list[Scene],
    options: list[PlanOptions] | PlanOptions | None = None,
    use_cache: bool = True,
    cancelled: Cancelled | None = None,
) -> list[PlanResult]:
    """``WorldActionModel.plan``: a 4 s trajectory per scene (see there)."""
    opts = per_request(options, len(scenes), PlanOptions)
    ctx = runs.context(scenes)
    cfg, L = runs.cfg, runs.policy_layout
    opts = [checked_options(f"options[{i}]", o, cfg) for i, o in enumerate(opts)]
    with torch.inference_mode():
        x_ctx, cache, dprobs = decision_prefix(runs, L, ctx, use_cache)
        # choose decisions per sample; expand rows over samples
        row_req, row_sample, decisions = [], [], []
        for i, o in enumerate(opts):
            for s, d in enumerate(choose_decisions(runs, dprobs[i].cpu(), o)):
                row_req.append(i)
                row_sample.append(s)
                decisions.append(d)
        rows = torch.tensor(row_req, device=runs.device)
        dec = torch.tensor(decisions, dtype=torch.long, device=runs.device)
        x_dec = runs.model.embed(Kind.DECISION, dec[:, None])
        if cache is not None:
            cache = cache.select(rows)
            runs.run(L, x_dec, "decision", "decision", cache)
            step_fn = _action_step_cached(runs, L, cache)
        else:
            step_fn = _action_step_full(runs, L, torch.cat([x_ctx.index_select(0, rows), x_dec], dim=1))
        n, V = cfg.n_action_tokens, cfg.action_vocab
        gens = [generator(opts[i].seed, "plan-noise", s) for i, s in zip(row_req, row_sample, strict=True)]
        if cfg.decision_tube_mps2 is None:
            init = torch.stack([torch.randint(0, V, (n,), generator=g) for g in gens]).to(runs.device)
        else:
            lo, hi = decision_tube(runs, ctx.velocity.index_select(0, rows.cpu()), decisions)
            init = torch.stack([runs.tokenizer.draw_in_tube(a, b, g) for a, b, g in zip(lo, hi, gens, strict=True)])
            step_fn = _in_tube(step_fn, runs.tokenizer.tube_mask(lo, hi).to(runs.device))
            init = init.to(runs.device)
        tokens, committed, stats = edit(step_fn, init, edit_groups(row_req, opts, runs.device), cancelled)
        return _results(runs, opts, ctx, dprobs, rows, row_req, decisions, tokens, committed, stats)


def choose_decisions(runs: ModelRuns, probs: Tensor, o: PlanOptions) -> list[int]:
    """A request's decision per sample: the given one, the argmax, or drawn from the top-D."""
    if isinstance(o.decision, int) and not isinstance(o.decision, bool):
        return [o.decision] * o.n_samples
    if o.decision == "argmax":
        return [int(probs.argmax())] * o.n_samples
    top = torch.as_tensor(runs.decisions.top_d(probs.numpy(), o.top_d))
    p = probs[top].double()
    draws = torch.multinomial(p / p.sum(), o.n_samples, replacement=True, generator=generator(o.seed, "decision"))
    return top[draws].tolist()


def decision_tube(runs: ModelRuns, velocity: Tensor, decisions: list[int]) -> tuple[Tensor, Tensor]:
    """Each row's tube of action tokens (``ModelConfig.decision_tube_mps2``): around its
    decision's own controls at the row's speed (``DecisionVocabulary.accelerations``), the grid
    bounds (R, 40, 2) of ``ActionTokenizer.tube``."""
    speeds = velocity.double().norm(dim=-1).tolist()
    controls = torch.stack(
        [torch.from_numpy(runs.decisions.accelerations(v)[d]) for v, d in zip(speeds, decisions, strict=True)]
    )
    return runs.tokenizer.tube(controls, runs.cfg.decision_tube_mps2)


def _in_tube(step_fn, allowed: Tensor):
    """The editing step with each position's distribution renormalised over its tube."""

    def step(tokens: Tensor) -> Tensor:
        p = step_fn(tokens) * allowed
        return p / p.sum(-1, keepdim=True).clamp_min(1e-30)

    return step


def _action_step_cached(runs: ModelRuns, L: Layout, cache: KVCache):
    def step(tokens: Tensor) -> Tensor:
        h = runs.run(L, runs.model.embed(Kind.ACTION, tokens), "actions", "actions", cache)
        return runs.probs(runs.model.action_head, h)

    return step


def _action_step_full(runs: ModelRuns, L: Layout, prefix: Tensor):
    def step(tokens: Tensor) -> Tensor:
        x = torch.cat([prefix, runs.model.embed(Kind.ACTION, tokens)], dim=1)
        h = runs.run(L, x, "task", "actions", None)
        return runs.probs(runs.model.action_head, h[:, L.starts["actions"] :])

    return step


def _results(
    runs: ModelRuns, opts, ctx, dprobs, rows, row_req, decisions, tokens, committed, stats
) -> list[PlanResult]:
    o_mode = [o.decoding for o in opts]
    vel = ctx.velocity.index_select(0, rows.cpu())
    accel = torch.empty(tokens.shape[0], tokens.shape[1], 2, dtype=torch.float64)
    poses = torch.empty(tokens.shape[0], tokens.shape[1], 3, dtype=torch.float64)
    for mode in set(o_mode):
        sel = torch.tensor([j for j, i in enumerate(row_req) if o_mode[i] == mode])
        decoded = runs.tokenizer.decode(committed[sel.to(runs.device)].cpu(), vel[sel], mode=mode)
        accel[sel], poses[sel] = decoded["accelerations"], decoded["poses"]
    navsim = runs.tokenizer.navsim_poses(poses)
    conf = committed.gather(-1, tokens[..., None]).squeeze(-1).cpu()
    ent = normalized_entropy(committed).cpu()
    dprobs = dprobs.cpu()
    results = []
    for i, o in enumerate(opts):
        top = dprobs[i].topk(TOPK_DECISIONS)
        samples = []
        for j in (j for j, r in enumerate(row_req) if r == i):
            samples.append(
                PlanSample(
                    decision_index=decisions[j],
                    decision_probability=float(dprobs[i, decisions[j]]),
                    poses=poses[j].numpy(),
                    navsim_poses=navsim[j].numpy(),
                    accelerations=accel[j].numpy(),
                    action_tokens=tokens[j].cpu().numpy(),
                    confidence=conf[j].numpy(),
                    entropy=ent[j].numpy(),
                    rounds=stats[j],
                    probabilities=committed[j].cpu().numpy() if o.return_probabilities else None,
                )
            )
        topk = [(int(k), float(v)) for v, k in zip(top.values, top.indices, strict=True)]
        results.append(PlanResult(samples, topk))
    return results
