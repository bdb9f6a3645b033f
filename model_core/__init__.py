"""The Discrete-WAM model core: configuration, tokenizers, backbone, layouts, checkpoints, engine."""

from .action_tokens import ActionTokenizer
from .calls import (
    Actions,
    EditOptions,
    InputError,
    LateralShift,
    PlanOptions,
    Scene,
)
from .checkpoint import CheckpointError, save_checkpoint
from .config import PRESETS, ModelConfig
from .decisions import DecisionVocabulary
from .engine import WorldActionModel, load_checkpoint
from .model import DiscreteWAM, build_model, count_parameters
from .spec import ModelSpec, load_spec
from .vision import VQVAE

__all__ = [
    "ActionTokenizer",
    "Actions",
    "CheckpointError",
    "DecisionVocabulary",
    "DiscreteWAM",
    "EditOptions",
    "InputError",
    "LateralShift",
    "ModelConfig",
    "ModelSpec",
    "PRESETS",
    "PlanOptions",
    "Scene",
    "VQVAE",
    "WorldActionModel",
    "build_model",
    "count_parameters",
    "load_checkpoint",
    "load_spec",
    "save_checkpoint",
]
