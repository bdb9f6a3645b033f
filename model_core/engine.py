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
``inputs`` checks a call's scenes and actions once; ``runs`` holds the model and runs it (a call's
context, the runs against the KV cache); ``policy`` plans (decision, action editing, decoding) and
``world`` imagines and scores surprise, both on ``runs``; ``editing`` is the round loop both share;
``autoregressive`` is the paper's latency baseline.

Units and frames: ego frame at the current time, x forward, y left; metres, seconds, radians,
m/s and m/s^2.
"""

from __future__ import annotations

import os

import numpy as np
import torch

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
from .model import DiscreteWAM
from .runs import ModelRuns
from .runtime import resolve_dtype, tune_allocator
from .spec import ModelSpec, spec_fields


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
        self.runs = ModelRuns(self, model)

    @property
    def model(self) -> DiscreteWAM:
        return self.runs.model

    @property
    def pass_rows(self) -> int | None:
        """The most rows of one world-model pass (None: a call's all)."""
        return self.runs.pass_rows

    @pass_rows.setter
    def pass_rows(self, rows: int | None) -> None:
        self.runs.pass_rows = rows

    @property
    def device(self) -> torch.device:
        return self.runs.device

    @property
    def dtype(self) -> torch.dtype:
        return self.runs.dtype

    @property
    def weights_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.model.state_dict().values())

    # ------------------------------------------------------------------ the tokenizer
    def encode_frames(self, frames) -> np.ndarray:
        """uint8 RGB (B, H, W, 3) -> VQ ids (B, tokens_per_frame)."""
        frames = np.asarray(frames)
        if not frames.flags.writeable:  # e.g. a PIL image's buffer: torch warns on read-only memory
            frames = frames.copy()
        with torch.inference_mode():
            return self.runs.encode_prepared(self.model.vq.prepare(torch.as_tensor(frames))).cpu().numpy()

    def decode_frames(self, tokens) -> np.ndarray:
        """VQ ids (B, tokens_per_frame) -> uint8 RGB (B, H, W, 3)."""
        with torch.inference_mode():
            return self.model.vq.decode(torch.as_tensor(np.asarray(tokens)).long()).numpy()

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
        return policy.plan(self.runs, scenes, options, use_cache, cancelled)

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
        return world.imagine(self.runs, scenes, actions, options, decode, cancelled)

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
        return world.surprise(self.runs, scenes, factual, counterfactuals, options, pixel_l1, cancelled)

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
