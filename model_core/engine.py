"""WorldActionModel: batched ``plan()``, ``imagine()`` and ``surprise()`` of Discrete-WAM ("Discrete-WAM:
Unified Discrete Vision-Action Token Editing for World-Policy Learning", the paper this project
implements: hierarchical decision, parallel token editing, action-conditioned world model).

Inference pattern. The context (task token, camera frames, ego state, navigation command) is
causal and comes first, so its KV cache is exact: it is computed once per request and expanded
over that request's decision samples or counterfactuals. Only the edited block (40 action tokens,
or the future visual tokens) is run per round, against the cache; heads run only on the edited
positions; softmax, entropy and KL are fp32 whatever the weights' dtype.

Seeds. Every random draw (initial noise of an edited block, decision sampling, token sampling
at a temperature) comes from a ``torch.Generator`` seeded by hashing the request's seed with the
draw's purpose and sample index, so an answer never depends on the other requests in its batch.

Units and frames: ego frame at the current time, x forward, y left; metres, seconds, radians,
m/s and m/s^2.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from schedulers.base import normalized_entropy

from . import world
from .action_tokens import ActionTokenizer
from .calls import (
    Actions,
    Cancelled,
    ImagineResult,
    InputError,
    LateralShift,
    PlanOptions,
    PlanResult,
    PlanSample,
    Scene,
    SurpriseResult,
    check_edit,
    check_plan_options,
    finite,
    pair,
    per_request,
)
from .checkpoint import checkpoint_hash, load_model
from .config import ModelConfig
from .decisions import DecisionVocabulary
from .editing import edit, edit_groups
from .layouts import TASK_TOKEN, Kind, Layout, Special, nav_token, policy_layout, world_layout
from .model import DiscreteWAM
from .runtime import generator, resolve_dtype, tune_allocator
from .transformer import KVCache

TOPK_DECISIONS = 5


@dataclass
class _Context:
    """Validated, tokenised scenes."""

    frame_tokens: Tensor  # (B, F * N) long
    ego: Tensor  # (B, 5) float32
    nav: Tensor  # (B,) long
    velocity: Tensor  # (B, 2) float64


# ---------------------------------------------------------------------- the engine
class WorldActionModel:
    def __init__(
        self,
        model: DiscreteWAM,
        *,
        name: str = "discrete-wam",
        checkpoint_id: str = "unsaved",
        card: dict | None = None,
    ) -> None:
        tune_allocator()
        self.model = model.eval()
        self.cfg: ModelConfig = model.cfg
        self.name, self.checkpoint_id, self.card = name, checkpoint_id, card or {}
        self.tokenizer = ActionTokenizer(self.cfg)
        self.decisions = DecisionVocabulary(self.cfg)
        self.policy = policy_layout(self.cfg)
        self.policy_ar = policy_layout(self.cfg, causal_actions=True)
        self.world = world_layout(self.cfg)

    @property
    def device(self) -> torch.device:
        return self.model.action_head.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.model.action_head.weight.dtype

    # ------------------------------------------------------------------ validation
    def check_scene(self, scene: Scene, where: str = "scene") -> None:
        """Validate one scene without running the model; raises InputError naming the field
        (``scene.frames``, ``scene.velocity`` ...)."""
        self._scene_tokens(where, scene)
        self._scene_state(where, scene)

    def check_actions(self, actions: Actions, scene: Scene, where: str = "actions") -> None:
        """Validate an action sequence for a scene; raises InputError naming the field."""
        self._actions(where, actions, torch.tensor(pair(scene.velocity, "scene.velocity"), dtype=torch.float64))

    def check_plan_options(self, o: PlanOptions, where: str = "options") -> None:
        """Validate planning options for this model; raises InputError naming the field."""
        check_edit(where, o.scheduler, o.scheduler_params, o.rounds)
        check_plan_options(where, o, self.cfg)

    def _scene_state(self, where: str, s: Scene) -> tuple[list[float], int]:
        values = [
            *pair(s.velocity, f"{where}.velocity"),
            *pair(s.acceleration, f"{where}.acceleration"),
            finite(s.yaw_rate, f"{where}.yaw_rate"),
        ]
        try:
            return values, nav_token(s.command)
        except ValueError as e:
            raise InputError(f"{where}.command", str(e)) from None

    def _scene_tokens(self, where: str, s: Scene) -> tuple[Tensor | None, Tensor | None]:
        cfg = self.cfg
        F, N = cfg.n_context_frames, cfg.tokens_per_frame
        if (s.frames is None) == (s.frame_tokens is None):
            raise InputError(where, "give exactly one of frames or frame_tokens")
        if s.frame_tokens is not None:
            t = torch.as_tensor(np.asarray(s.frame_tokens))
            if t.shape != (F, N):
                raise InputError(f"{where}.frame_tokens", f"must have shape ({F}, {N}), got {tuple(t.shape)}")
            if t.is_floating_point() or t.dtype == torch.bool:
                raise InputError(f"{where}.frame_tokens", "must be integers")
            if int(t.min()) < 0 or int(t.max()) >= cfg.codebook_size:
                raise InputError(f"{where}.frame_tokens", f"ids must lie in [0, {cfg.codebook_size})")
            return t.long().reshape(-1), None
        fr = torch.as_tensor(np.asarray(s.frames))
        if fr.dim() != 4 or fr.shape[0] != F or fr.shape[-1] != 3:
            raise InputError(f"{where}.frames", f"needs {F} RGB frames (oldest first), got shape {tuple(fr.shape)}")
        if fr.dtype != torch.uint8:
            raise InputError(f"{where}.frames", "must be uint8 RGB")
        try:
            self.model.vq.prepare(fr[:1])  # size / aspect check only
        except ValueError as e:
            raise InputError(f"{where}.frames", str(e)) from None
        return None, fr

    def _context(self, scenes: list[Scene]) -> _Context:
        if not scenes:
            raise InputError("scenes", "at least one scene is required")
        tokens: list[Tensor | None] = []
        to_encode: list[tuple[int, Tensor]] = []
        ego, nav, vel = [], [], []
        for i, s in enumerate(scenes):
            t, fr = self._scene_tokens(f"scenes[{i}]", s)
            tokens.append(t)
            if fr is not None:
                to_encode.append((i, fr))
            values, nav_id = self._scene_state(f"scenes[{i}]", s)
            nav.append(nav_id)
            ego.append(values)
            vel.append(values[:2])
        if to_encode:
            # the tokenizer over every frame that came as pixels
            frames = [self.model.vq.prepare(fr) for _, fr in to_encode]
            with torch.inference_mode():
                ids = self._encode_prepared(torch.cat(frames))
            per = ids.view(len(to_encode), -1)
            for (i, _), row in zip(to_encode, per, strict=True):
                tokens[i] = row.cpu()
        return _Context(
            frame_tokens=torch.stack(tokens).to(self.device),  # type: ignore[arg-type]
            ego=torch.tensor(ego, dtype=torch.float32, device=self.device)[:, : self.cfg.ego_state_dim],
            nav=torch.tensor(nav, dtype=torch.long, device=self.device),
            velocity=torch.tensor(vel, dtype=torch.float64),
        )

    def _encode_prepared(self, x: Tensor) -> Tensor:
        """VQ ids of prepared frames (B, 3, H, W), one frame per pass, so that a frame's tokens
        never depend on the frames it is batched with: in bf16 the convolution kernels give a
        frame slightly different sums at different batch sizes and even at different places in
        one batch (one pass over a scene's frames against one frame at a time changed up to 8 of
        384 tokens and moved plans by 3 m). The closed loop (a frame at a time) and the service
        (every frame of a batch) then see the same tokens."""
        vq = self.model.vq
        x = x.to(self.device, self.dtype)
        return torch.cat([vq.quantize(vq.quant_conv(vq.encoder(x[k : k + 1])))[1] for k in range(len(x))])

    def encode_frames(self, frames) -> np.ndarray:
        """uint8 RGB (B, H, W, 3) -> VQ ids (B, tokens_per_frame)."""
        frames = np.asarray(frames)
        if not frames.flags.writeable:  # e.g. a PIL image's buffer: torch warns on read-only memory
            frames = frames.copy()
        with torch.inference_mode():
            return self._encode_prepared(self.model.vq.prepare(torch.as_tensor(frames))).cpu().numpy()

    def decode_frames(self, tokens) -> np.ndarray:
        """VQ ids (B, tokens_per_frame) -> uint8 RGB (B, H, W, 3)."""
        with torch.inference_mode():
            return self.model.vq.decode(torch.as_tensor(np.asarray(tokens)).long()).numpy()

    def _actions(self, where: str, a: Actions, velocity: Tensor) -> tuple[Tensor, Tensor]:
        """An ``Actions`` -> (ids (40, 4), weights (40, 4)) soft action tokens."""
        given = [x is not None for x in (a.trajectory, a.accelerations, a.tokens)]
        if sum(given) != 1:
            raise InputError(where, "give exactly one of trajectory, accelerations or tokens")
        n = self.cfg.n_action_tokens
        if a.tokens is not None:
            t = torch.as_tensor(np.asarray(a.tokens))
            if t.shape != (n,) or t.is_floating_point():
                raise InputError(f"{where}.tokens", f"must be {n} integer ids")
            if int(t.min()) < 0 or int(t.max()) >= self.cfg.action_vocab:
                raise InputError(f"{where}.tokens", f"ids must lie in [0, {self.cfg.action_vocab})")
            ids = torch.zeros(n, 4, dtype=torch.long)
            w = torch.zeros(n, 4, dtype=torch.float64)
            ids[:, 0], w[:, 0] = t.long(), 1.0
            return ids, w
        if a.accelerations is not None:
            acc = np.asarray(a.accelerations, dtype=np.float64)
            if acc.shape != (n, 2):
                raise InputError(f"{where}.accelerations", f"must have shape ({n}, 2), got {acc.shape}")
            if not np.isfinite(acc).all():
                raise InputError(f"{where}.accelerations", "must be finite")
            return self.tokenizer.soft_labels(torch.from_numpy(acc))
        try:
            return self.tokenizer.encode(a.trajectory, velocity.numpy())
        except ValueError as e:
            raise InputError(f"{where}.trajectory", str(e)) from None

    # ------------------------------------------------------------------ running the model
    def _segment_embeds(self, layout: Layout, ctx: _Context) -> Tensor:
        """Embeddings of the context segments [task, frames, ego, nav] of ``layout``."""
        B = ctx.nav.shape[0]
        task = torch.full((B, 1), int(TASK_TOKEN[layout.mode]), dtype=torch.long, device=self.device)
        payloads = {"task": task, "frames": ctx.frame_tokens, "ego": ctx.ego, "nav": ctx.nav[:, None]}
        return self.model.embed_segments(layout, payloads, "task", "nav")

    def _special(self, n: int, token) -> Tensor:
        return self.model.embed(Kind.SPECIAL, torch.full((n, 1), int(token), dtype=torch.long, device=self.device))

    def _run(self, layout: Layout, x: Tensor, first: str, last: str, cache: KVCache | None) -> Tensor:
        """Run segments ``first``..``last`` (embeddings ``x``) against the cache (or alone when
        ``cache`` is None and ``first`` is the layout's first segment). Returns hidden states."""
        start, end = layout.starts[first], layout.end_of(last)
        if x.shape[1] != end - start:
            raise AssertionError(f"embeddings cover {x.shape[1]} positions, segments {first}..{last} {end - start}")
        mask = layout.mask()[start:end, :end]
        mask = None if bool(mask.all()) else mask.to(self.device)
        pos = layout.positions()[:, start:end].to(self.device)
        return self.model.hidden(x, pos, mask, cache, start)

    def _prefill(self, layout: Layout, x: Tensor, last: str) -> tuple[KVCache, Tensor]:
        cache = KVCache.empty(self.cfg, x.shape[0], layout.length, self.device, self.dtype)
        h = self._run(layout, x, layout.segments[0].name, last, cache)
        cache.length = layout.end_of(last)
        return cache, h

    def _probs(self, head, h: Tensor) -> Tensor:
        return torch.softmax(self.model.logits(head, h), dim=-1)

    # ------------------------------------------------------------------ plan
    def plan(
        self,
        scenes: list[Scene],
        options: list[PlanOptions] | PlanOptions | None = None,
        use_cache: bool = True,
        cancelled: Cancelled | None = None,
    ) -> list[PlanResult]:
        """Plan a 4 s trajectory for each scene.

        Hierarchical: the decision head at the decision-query position gives p(D | C); a decision
        is chosen (argmax, sampled from the top-D, or given), then the 40 action tokens start
        from seeded uniform noise and are edited for up to ``rounds`` rounds under the request's
        scheduler. Trajectories are decoded from the committed distributions (expectation or
        mode-aware) and integrated from the scene's current velocity. Poses are ego-frame
        (x forward, y left, metres; heading in radians) at 0.1 .. 4.0 s, and NAVSIM's 8 poses
        at 0.5 .. 4.0 s. ``use_cache=False`` recomputes the whole sequence every round (the
        benchmark's reference; results agree with the cached path).
        """
        opts = per_request(options, len(scenes), PlanOptions)
        ctx = self._context(scenes)
        cfg, L = self.cfg, self.policy
        for i, o in enumerate(opts):
            self.check_plan_options(o, f"options[{i}]")
        with torch.inference_mode():
            x_ctx = torch.cat([self._segment_embeds(L, ctx), self._special(len(scenes), Special.DECISION_QUERY)], dim=1)
            if use_cache:
                cache, h = self._prefill(L, x_ctx, "decision_query")
            else:
                h = self._run(L, x_ctx, "task", "decision_query", None)
            dprobs = self._probs(self.model.decision_head, h[:, -1])  # (B, n_decisions)
            # choose decisions per sample; expand rows over samples
            row_req, row_sample, decisions = [], [], []
            for i, o in enumerate(opts):
                chosen = self._choose_decisions(dprobs[i].cpu(), o)
                for s, d in enumerate(chosen):
                    row_req.append(i)
                    row_sample.append(s)
                    decisions.append(d)
            rows = torch.tensor(row_req, device=self.device)
            dec = torch.tensor(decisions, dtype=torch.long, device=self.device)
            x_dec = self.model.embed(Kind.DECISION, dec[:, None])
            if use_cache:
                cache = cache.select(rows)
                self._run(L, x_dec, "decision", "decision", cache)
                step_fn = self._action_step_cached(L, cache)
            else:
                prefix = torch.cat([x_ctx.index_select(0, rows), x_dec], dim=1)
                step_fn = self._action_step_full(L, prefix)
            n, V = cfg.n_action_tokens, cfg.action_vocab
            init = torch.stack(
                [
                    torch.randint(0, V, (n,), generator=generator(opts[i].seed, "plan-noise", s))
                    for i, s in zip(row_req, row_sample, strict=True)
                ]
            ).to(self.device)
            tokens, committed, stats = edit(step_fn, init, edit_groups(row_req, opts, self.device), cancelled)
            return self._plan_results(opts, ctx, dprobs, rows, row_req, decisions, tokens, committed, stats)

    def _choose_decisions(self, probs: Tensor, o: PlanOptions) -> list[int]:
        if isinstance(o.decision, int) and not isinstance(o.decision, bool):
            return [o.decision] * o.n_samples
        if o.decision == "argmax":
            return [int(probs.argmax())] * o.n_samples
        top = torch.as_tensor(self.decisions.top_d(probs.numpy(), o.top_d))
        p = probs[top].double()
        draws = torch.multinomial(p / p.sum(), o.n_samples, replacement=True, generator=generator(o.seed, "decision"))
        return top[draws].tolist()

    def _action_step_cached(self, L: Layout, cache: KVCache):
        def step(tokens: Tensor) -> Tensor:
            h = self._run(L, self.model.embed(Kind.ACTION, tokens), "actions", "actions", cache)
            return self._probs(self.model.action_head, h)

        return step

    def _action_step_full(self, L: Layout, prefix: Tensor):
        def step(tokens: Tensor) -> Tensor:
            x = torch.cat([prefix, self.model.embed(Kind.ACTION, tokens)], dim=1)
            h = self._run(L, x, "task", "actions", None)
            return self._probs(self.model.action_head, h[:, L.starts["actions"] :])

        return step

    def _plan_results(self, opts, ctx, dprobs, rows, row_req, decisions, tokens, committed, stats):
        o_mode = [o.decoding for o in opts]
        vel = ctx.velocity.index_select(0, rows.cpu())
        accel = torch.empty(tokens.shape[0], tokens.shape[1], 2, dtype=torch.float64)
        poses = torch.empty(tokens.shape[0], tokens.shape[1], 3, dtype=torch.float64)
        for mode in set(o_mode):
            sel = torch.tensor([j for j, i in enumerate(row_req) if o_mode[i] == mode])
            decoded = self.tokenizer.decode(committed[sel.to(self.device)].cpu(), vel[sel], mode=mode)
            accel[sel], poses[sel] = decoded["accelerations"], decoded["poses"]
        navsim = self.tokenizer.navsim_poses(poses)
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

    # ------------------------------------------------------------------ world model (``world``)
    def imagine(
        self,
        scenes: list[Scene],
        actions: list[Actions | None],
        options=None,
        decode: bool = True,
        cancelled: Cancelled | None = None,
    ) -> list[ImagineResult]:
        """Action-conditioned future frames, p(V_future | C, A): ``world.imagine``."""
        return world.imagine(self, scenes, actions, options, decode, cancelled)

    def surprise(
        self,
        scenes: list[Scene],
        factual: list[Actions | None],
        counterfactuals: list[list[Actions | LateralShift]],
        options=None,
        pixel_l1: bool = False,
        cancelled: Cancelled | None = None,
    ) -> list[SurpriseResult]:
        """S = KL(p(V_future | A, C) || p(V_future | A~, C)) per counterfactual: ``world.surprise``."""
        return world.surprise(self, scenes, factual, counterfactuals, options, pixel_l1, cancelled)

    # ------------------------------------------------------------------ misc
    def warmup(self) -> None:
        """One tiny call of each kind so the first request does not pay for lazy initialisation."""
        cfg = self.cfg
        scene = Scene(velocity=(10.0, 0.0), frame_tokens=np.zeros((cfg.n_context_frames, cfg.tokens_per_frame), int))
        self.plan([scene], PlanOptions(rounds=2))
        self.surprise(
            [scene],
            [Actions(accelerations=np.zeros((cfg.n_action_tokens, 2)))],
            [[Actions(accelerations=np.full((cfg.n_action_tokens, 2), 0.5))]],
        )

    def describe(self) -> dict:
        return {
            "name": self.name,
            "checkpoint": self.checkpoint_id,
            "device": str(self.device),
            "dtype": str(self.dtype).replace("torch.", ""),
            "config": self.cfg.to_dict(),
            "card": self.card,
        }


# ---------------------------------------------------------------------- helpers
def load_checkpoint(
    path: str | os.PathLike, device: str = "cpu", dtype: str | torch.dtype = "auto"
) -> WorldActionModel:
    """Load a checkpoint directory as a ``WorldActionModel`` (bf16 where the CPU or GPU supports it)."""
    dev = torch.device(device)
    dt = resolve_dtype(dtype, dev)
    model, raw = load_model(path, device=dev, dtype=dt)
    name = raw.get("card", {}).get("name") or raw.get("preset") or "discrete-wam"
    return WorldActionModel(model, name=name, checkpoint_id=checkpoint_hash(path), card=raw.get("card", {}))
