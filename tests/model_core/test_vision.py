import numpy as np
import pytest
import torch

from model_core import ModelConfig
from model_core.model import build_model


@pytest.fixture(scope="module")
def vq():
    return build_model(ModelConfig.from_name("test"), seed=3).vq


def test_encode_decode_shapes(vq):
    """uint8 RGB -> one token per 16x16 patch -> uint8 RGB of the model's size."""
    img = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (2, 32, 64, 3), dtype=np.uint8))
    ids = vq.encode(img)
    assert ids.shape == (2, 8) and ids.dtype == torch.long
    assert int(ids.min()) >= 0 and int(ids.max()) < 64
    out = vq.decode(ids)
    assert out.shape == (2, 32, 64, 3) and out.dtype == torch.uint8


def test_same_aspect_ratio_is_resized(vq):
    """An image of twice the size (same aspect) is resized and tokenised like a downscaled copy."""
    yy, xx = np.meshgrid(np.linspace(0, 1, 64), np.linspace(0, 1, 128), indexing="ij")
    big_np = np.stack([xx, yy, xx * yy], -1) * 255
    big = torch.from_numpy(big_np.round().astype(np.uint8))[None]  # 128x64, smooth
    small = torch.from_numpy(big_np[::2, ::2].round().astype(np.uint8))[None]
    assert vq.encode(big).shape == (1, 8)
    x_big, x_small = vq.prepare(big), vq.prepare(small)
    assert x_big.shape == x_small.shape
    assert (x_big - x_small).abs().mean() < 0.02


def test_other_aspect_ratio_is_refused(vq):
    """A square image for a 2:1 model is refused with both sizes named."""
    with pytest.raises(ValueError, match="64x64.*64x32"):
        vq.encode(torch.zeros(1, 64, 64, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="uint8"):
        vq.encode(torch.zeros(1, 32, 64, 3))


def test_decode_refuses_bad_ids(vq):
    """Out-of-range ids and wrong lengths are refused."""
    with pytest.raises(ValueError, match="lie in"):
        vq.decode(torch.full((1, 8), 64))
    with pytest.raises(ValueError, match="shape"):
        vq.decode(torch.zeros(1, 7, dtype=torch.long))


def test_straight_through_gradient(vq):
    """The quantiser passes gradients to the encoder (straight-through) and to the codebook."""
    vq.train()
    x = torch.rand(1, 3, 32, 64) * 2 - 1
    rec, _, loss = vq(x)
    (rec.pow(2).mean() + loss).backward()
    assert vq.encoder.conv_in.weight.grad is not None and vq.encoder.conv_in.weight.grad.abs().sum() > 0
    assert vq.codebook.weight.grad is not None
    vq.zero_grad()
    vq.eval()


def test_codebook_is_l2_normalised_in_lookup(vq):
    """Scaling a codebook vector does not change which code an input maps to (cosine lookup)."""
    z = torch.randn(1, 8, 2, 4)
    _, ids, _ = vq.quantize(z)
    with torch.no_grad():
        vq.codebook.weight.mul_(3.0)
    _, ids2, _ = vq.quantize(z)
    with torch.no_grad():
        vq.codebook.weight.div_(3.0)
    assert torch.equal(ids, ids2)
