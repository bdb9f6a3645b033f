"""The model and what runs it (``ModelRuns``): its layouts, a call's scenes made a ``Context``
(checked where not checked already, pixels through the VQ encoder), the context segments'
embeddings, a run of segments against the KV cache, the prefill, the heads' probabilities.
``policy`` and ``world`` take it, typed, and call nothing above it; the engine
(``WorldActionModel``) is the facade over them."""

from __future__ import annotations

import torch
from torch import Tensor

from .calls import InputError, Scene
from .inputs import Context, checked_scene
from .layouts import TASK_TOKEN, Kind, Layout, policy_layout, world_layout
from .model import DiscreteWAM
from .spec import ModelSpec
from .transformer import KVCache


class ModelRuns:
    def __init__(self, spec: ModelSpec, model: DiscreteWAM) -> None:
        self.model = model.eval()
        self.cfg, self.tokenizer, self.decisions = spec.cfg, spec.tokenizer, spec.decisions
        self.policy_layout = policy_layout(self.cfg)
        self.policy_ar_layout = policy_layout(self.cfg, causal_actions=True)
        self.world_layout = world_layout(self.cfg)
        self.pass_rows: int | None = None  # the most rows of one world-model pass (None: a call's all)

    @property
    def device(self) -> torch.device:
        return self.model.action_head.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.model.action_head.weight.dtype

    # ------------------------------------------------------------------ the tokenizer
    def encode_prepared(self, x: Tensor) -> Tensor:
        """VQ ids of prepared frames (B, 3, H, W), one frame per pass, so that a frame's tokens
        never depend on the frames it is batched with: in bf16 the convolution kernels give a
        frame slightly different sums at different batch sizes and even at different places in
        one batch (one pass over a scene's frames against one frame at a time changed up to 8 of
        384 tokens and moved plans by 3 m). The closed loop (a frame at a time) and the service
        (every frame of a batch) then see the same tokens."""
        vq = self.model.vq
        x = x.to(self.device, self.dtype)
        return torch.cat([vq.quantize(vq.quant_conv(vq.encoder(x[k : k + 1])))[1] for k in range(len(x))])

    # ------------------------------------------------------------------ running the model
    def segment_embeds(self, layout: Layout, ctx: Context) -> Tensor:
        """Embeddings of the context segments [task, frames, ego, nav] of ``layout``."""
        B = ctx.nav.shape[0]
        task = torch.full((B, 1), int(TASK_TOKEN[layout.mode]), dtype=torch.long, device=self.device)
        payloads = {"task": task, "frames": ctx.frame_tokens, "ego": ctx.ego, "nav": ctx.nav[:, None]}
        return self.model.embed_segments(layout, payloads, "task", "nav")

    def special(self, n: int, token) -> Tensor:
        return self.model.embed(Kind.SPECIAL, torch.full((n, 1), int(token), dtype=torch.long, device=self.device))

    def run(self, layout: Layout, x: Tensor, first: str, last: str, cache: KVCache | None) -> Tensor:
        """Run segments ``first``..``last`` (embeddings ``x``) against the cache (or alone when
        ``cache`` is None and ``first`` is the layout's first segment). Returns hidden states."""
        start, end = layout.starts[first], layout.end_of(last)
        if x.shape[1] != end - start:
            raise AssertionError(f"embeddings cover {x.shape[1]} positions, segments {first}..{last} {end - start}")
        mask = layout.mask()[start:end, :end]
        mask = None if bool(mask.all()) else mask.to(self.device)
        pos = layout.positions()[:, start:end].to(self.device)
        return self.model.hidden(x, pos, mask, cache, start)

    def prefill(self, layout: Layout, x: Tensor, last: str) -> tuple[KVCache, Tensor]:
        cache = KVCache.empty(self.cfg, x.shape[0], layout.length, self.device, self.dtype)
        h = self.run(layout, x, layout.segments[0].name, last, cache)
        cache.length = layout.end_of(last)
        return cache, h

    def probs(self, head, h: Tensor) -> Tensor:
        return torch.softmax(self.model.logits(head, h), dim=-1)

    # ------------------------------------------------------------------ a call's context
    def context(self, scenes: list[Scene]) -> Context:
        """Check (where not checked already) and tokenise a call's scenes (``scenes[i]`` in the errors)."""
        if not scenes:
            raise InputError("scenes", "at least one scene is required")
        tokens: list[Tensor | None] = []
        to_encode: list[tuple[int, Tensor]] = []
        ego, nav, vel = [], [], []
        for i, s in enumerate(scenes):
            c = checked_scene(self, f"scenes[{i}]", s)
            tokens.append(None if c.frame_tokens is None else c.frame_tokens.reshape(-1))
            if c.frames is not None:
                to_encode.append((i, c.frames))
            nav.append(c.nav)
            ego.append(c.state)
            vel.append(c.state[:2])
        if to_encode:
            # the tokenizer over every frame that came as pixels
            frames = [self.model.vq.prepare(fr) for _, fr in to_encode]
            with torch.inference_mode():
                ids = self.encode_prepared(torch.cat(frames))
            per = ids.view(len(to_encode), -1)
            for (i, _), row in zip(to_encode, per, strict=True):
                tokens[i] = row.cpu()
        return Context(
            frame_tokens=torch.stack(tokens).to(self.device),  # type: ignore[arg-type]
            ego=torch.tensor(ego, dtype=torch.float32, device=self.device)[:, : self.cfg.ego_state_dim],
            nav=torch.tensor(nav, dtype=torch.long, device=self.device),
            velocity=torch.tensor(vel, dtype=torch.float64),
        )
