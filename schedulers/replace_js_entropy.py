from dataclasses import dataclass

from torch import Tensor

from .base import RoundInput, Scheduler, js_divergence


@dataclass
class ReplaceJSEntropy(Scheduler):
    """Update the tokens that are not settled: normalised entropy at least ``entropy_threshold``,
    Jensen-Shannon change from last round at least ``js_threshold`` (bits), or an argmax that
    moved since last round. Settled tokens keep their value."""

    name = "replace_js_entropy"
    description = "update tokens with high entropy, a large JS change, or an unstable argmax"
    bounds = {"entropy_threshold": (0.0, 1.0), "js_threshold": (0.0, 1.0)}
    entropy_threshold: float = 0.35
    js_threshold: float = 0.05

    def unsettled(self, rin: RoundInput, entropy: Tensor) -> Tensor:
        assert rin.prev_probs is not None
        moved = rin.probs.argmax(-1) != rin.prev_probs.argmax(-1)
        return (
            (entropy >= self.entropy_threshold)
            | (js_divergence(rin.probs, rin.prev_probs) >= self.js_threshold)
            | moved
        )

    def accept(self, rin: RoundInput, entropy: Tensor, confidence: Tensor) -> Tensor:
        return self.unsettled(rin, entropy)
