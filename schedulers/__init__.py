"""Token-editing schedulers (paper 4.3), registered by name; the registry is what the API accepts."""

from .autoregressive import NextTokenModel, decode_autoregressive
from .base import RoundInput, RoundOutput, RoundStats, Scheduler, js_divergence, normalized_entropy
from .full_replace import FullReplace
from .replace_confidence import ReplaceConfidence
from .replace_js_entropy import ReplaceJSEntropy
from .replace_js_freeze import ReplaceJSFreeze

REGISTRY: dict[str, type[Scheduler]] = {
    cls.name: cls for cls in (FullReplace, ReplaceConfidence, ReplaceJSEntropy, ReplaceJSFreeze)
}
DEFAULT_SCHEDULER = "replace_confidence"


def make_scheduler(name: str, params: dict | None = None) -> Scheduler:
    """A fresh scheduler (its own state) from a name and parameters; ValueError names the problem."""
    if name not in REGISTRY:
        raise ValueError(f"unknown scheduler; known: {sorted(REGISTRY)}")
    cls = REGISTRY[name]
    params = dict(params or {})
    if set(params) - set(cls.parameters()):
        raise ValueError(f"unknown parameter for {name}; it takes {sorted(cls.parameters())}")
    return cls(**params)


__all__ = [
    "REGISTRY",
    "DEFAULT_SCHEDULER",
    "make_scheduler",
    "Scheduler",
    "RoundInput",
    "RoundOutput",
    "RoundStats",
    "FullReplace",
    "ReplaceConfidence",
    "ReplaceJSEntropy",
    "ReplaceJSFreeze",
    "normalized_entropy",
    "js_divergence",
    "NextTokenModel",
    "decode_autoregressive",
]
