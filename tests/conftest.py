import numpy as np
import pytest
import torch

from model_core import ModelConfig, Scene, WorldActionModel, build_model


@pytest.fixture(scope="session")
def test_cfg() -> ModelConfig:
    return ModelConfig.from_name("test")


@pytest.fixture(scope="session")
def engine(test_cfg) -> WorldActionModel:
    """fp32 engine on the tiny test preset, random weights."""
    torch.manual_seed(0)
    return WorldActionModel(build_model(test_cfg, seed=1))


def make_scene(cfg: ModelConfig, seed: int = 0, pixels: bool = False, speed: float = 10.0, command: str = "straight"):
    rng = np.random.default_rng(seed)
    if pixels:
        frames = rng.integers(0, 256, (cfg.n_context_frames, cfg.image_height, cfg.image_width, 3), dtype=np.uint8)
        return Scene(velocity=(speed, 0.0), acceleration=(0.3, 0.0), frames=frames, command=command)
    tokens = rng.integers(0, cfg.codebook_size, (cfg.n_context_frames, cfg.tokens_per_frame))
    return Scene(velocity=(speed, 0.0), acceleration=(0.3, 0.0), yaw_rate=0.01, frame_tokens=tokens, command=command)
