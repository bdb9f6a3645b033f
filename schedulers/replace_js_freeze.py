from dataclasses import dataclass

import torch
from torch import Tensor

from .base import RoundInput
from .replace_js_entropy import ReplaceJSEntropy


@dataclass
class ReplaceJSFreeze(ReplaceJSEntropy):
    """``replace_js_entropy`` plus a hard freeze: a token settled for ``freeze_after`` consecutive
    rounds is frozen and never updated again."""

    name = "replace_js_freeze"
    description = "replace_js_entropy, freezing tokens settled for freeze_after consecutive rounds"
    bounds = {**ReplaceJSEntropy.bounds, "freeze_after": (1, 100)}
    freeze_after: int = 2

    def on_first_round(self, rin: RoundInput) -> None:
        self.state["stable"] = torch.zeros_like(rin.tokens)
        self.state["frozen"] = torch.zeros_like(rin.tokens, dtype=torch.bool)

    def accept(self, rin: RoundInput, entropy: Tensor, confidence: Tensor) -> Tensor:
        unsettled = self.unsettled(rin, entropy)
        stable = torch.where(unsettled, 0, self.state["stable"] + 1)
        frozen = self.state["frozen"] | (stable >= self.freeze_after)
        self.state["stable"], self.state["frozen"] = stable, frozen
        return unsettled & ~frozen
