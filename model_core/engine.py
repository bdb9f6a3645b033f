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

The engine is a facade over modules with one job each: ``spec`` is the model's description
without its weights (config, tokenizers, the input checks; the engine is a spec with its model);
``inputs`` checks a call's scenes and actions once and tokenises them; ``policy`` plans (decision,
action editing, decoding); ``world`` imagines and scores surprise; ``editing`` is the round loop
both share; ``autoregressive`` is the paper's latency baseline. The engine keeps the model, the
layouts and the runs against the cache.

Units and frames: ego frame at the current time, x forward, y left; metres, seconds, radians,
m/s and m/s^2.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import Tensor

from . import policy, world
from .calls import (
    Actions,
    Cancelled,
    ImagineResult,
    LateralShift,
    PlanOptions,
    PlanResult,
    Scene,
    SurpriseResult,
)
from .checkpoint import load_model
from .inputs import Context
from .layouts import TASK_TOKEN, Kind, Layout, policy_layout, world_layout
from .model import DiscreteWAM
from .runtime import resolve_dtype, tune_allocator
from .spec import ModelSpec, spec_fields
from .transformer import KVCache


# ---------------------------------------------------------------------- the engine
class WorldActionModel(ModelSpec):
    def __init__(
        self,
        model: DiscreteWAM,
        *,
        name: str = "discrete-wam",
        checkpoint_id: str = "unsaved",
        card: dict | None = None,
    ) -> None:
        tune_allocator()
        super().__init__(model.cfg, name=name, checkpoint_id=checkpoint_id, card=card)
        self.model = model.eval()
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

    @property
    def weights_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.model.state_dict().values())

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

    def encode_frames(self, frames) -> np.ndarray:
        """uint8 RGB (B, H, W, 3) -> VQ ids (B, tokens_per_frame)."""
        frames = np.asarray(frames)
        if not frames.flags.writeable:  # e.g. a PIL image's buffer: torch warns on read-only memory
            frames = frames.copy()
        with torch.inference_mode():
            return self.encode_prepared(self.model.vq.prepare(torch.as_tensor(frames))).cpu().numpy()

    def decode_frames(self, tokens) -> np.ndarray:
        """VQ ids (B, tokens_per_frame) -> uint8 RGB (B, H, W, 3)."""
        with torch.inference_mode():
            return self.model.vq.decode(torch.as_tensor(np.asarray(tokens)).long()).numpy()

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
        return policy.plan(self, scenes, options, use_cache, cancelled)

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


# ---------------------------------------------------------------------- helpers
def load_checkpoint(
    path: str | os.PathLike, device: str = "cpu", dtype: str | torch.dtype = "auto"
) -> WorldActionModel:
    """Load a checkpoint directory as a ``WorldActionModel`` (bf16 where the CPU or GPU supports it)."""
    dev = torch.device(device)
    dt = resolve_dtype(dtype, dev)
    model, raw = load_model(path, device=dev, dtype=dt)
    return WorldActionModel(model, **spec_fields(path, raw))
