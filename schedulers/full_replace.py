from dataclasses import dataclass

from torch import Tensor

from .base import RoundInput, Scheduler


@dataclass
class FullReplace(Scheduler):
    """Every token takes the new prediction every round (the paper's baseline)."""

    name = "full_replace"
    description = "replace every token with its new prediction each round"

    def accept(self, rin: RoundInput, entropy: Tensor, confidence: Tensor) -> Tensor:
        return rin.tokens.new_ones(rin.tokens.shape, dtype=bool)
