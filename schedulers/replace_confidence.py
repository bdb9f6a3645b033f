from dataclasses import dataclass

from torch import Tensor

from .base import RoundInput, Scheduler


@dataclass
class ReplaceConfidence(Scheduler):
    """Accept a token only where the candidate's probability reaches ``threshold``; the rest keep
    their current token for later rounds."""

    name = "replace_confidence"
    description = "accept tokens whose prediction confidence is at least the threshold"
    bounds = {"threshold": (0.0, 1.0)}
    threshold: float = 0.5

    def accept(self, rin: RoundInput, entropy: Tensor, confidence: Tensor) -> Tensor:
        return confidence >= self.threshold
