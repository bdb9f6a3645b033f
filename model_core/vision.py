"""VQ-VAE image tokenizer in the style of LlamaGen's VQ-16 (Sun et al., 2024).

Conv encoder downsampling by 16 (an optional pixel-unshuffle stem by ``vq_patchify``, then
``len(vq_channel_mult) - 1`` stride-2 convolutions), a projection to a low-dimensional code
space, an l2-normalised codebook (nearest code by cosine similarity) with a straight-through
estimator, and a mirrored decoder ending in a pixel shuffle. LlamaGen's attention in the middle
block is left out, and the stem replaces its full-resolution convolutions in the small presets,
to keep CPU training and encoding cheap at this scale.

Image size: ``encode`` takes uint8 RGB (B, H, W, 3). Images of the model's size are used as they
are; images with the same aspect ratio (within 1%) are resized to it (bilinear, antialiased);
any other aspect ratio is refused with a ValueError, since squashing would distort the scene.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig

ASPECT_TOLERANCE = 0.01


def check_image_size(cfg: ModelConfig, h: int, w: int) -> None:
    """Raises ValueError unless an h x w image is the model's size or has its aspect ratio.
    No tensor work: request checks run off the model thread, and torch's parallel kernels on
    a second thread slow the model thread's (two OpenMP teams on the same cores)."""
    H, W = cfg.image_height, cfg.image_width
    if (h, w) != (H, W) and abs((w / h) / (W / H) - 1.0) > ASPECT_TOLERANCE:
        raise ValueError(
            f"image is {w}x{h} (aspect {w / h:.3f}); the model takes {W}x{H} (aspect {W / H:.3f}) "
            "or the same aspect ratio"
        )


def _norm(ch: int) -> nn.GroupNorm:
    groups = next(g for g in (32, 16, 8, 4, 2, 1) if ch % g == 0)
    return nn.GroupNorm(groups, ch, eps=1e-6)


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.norm1, self.conv1 = _norm(cin), nn.Conv2d(cin, cout, 3, padding=1)
        self.norm2, self.conv2 = _norm(cout), nn.Conv2d(cout, cout, 3, padding=1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.skip(x) + h


class Encoder(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        chs = [cfg.vq_channels * m for m in cfg.vq_channel_mult]
        self.patchify = cfg.vq_patchify
        self.conv_in = nn.Conv2d(3 * self.patchify**2, chs[0], 3, padding=1)
        blocks: list[nn.Module] = []
        for i in range(len(chs)):
            blocks.append(ResBlock(chs[max(i - 1, 0)], chs[i]))
            if i < len(chs) - 1:
                blocks.append(nn.Conv2d(chs[i], chs[i], 3, stride=2, padding=1))
        self.blocks = nn.Sequential(*blocks)
        self.mid = ResBlock(chs[-1], chs[-1])
        self.norm_out = _norm(chs[-1])
        self.conv_out = nn.Conv2d(chs[-1], cfg.vq_z_channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        if self.patchify > 1:
            x = F.pixel_unshuffle(x, self.patchify)
        h = self.mid(self.blocks(self.conv_in(x)))
        return self.conv_out(F.silu(self.norm_out(h)))


class Decoder(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        chs = [cfg.vq_channels * m for m in reversed(cfg.vq_channel_mult)]
        self.conv_in = nn.Conv2d(cfg.vq_z_channels, chs[0], 3, padding=1)
        self.mid = ResBlock(chs[0], chs[0])
        blocks: list[nn.Module] = []
        for i in range(len(chs)):
            blocks.append(ResBlock(chs[max(i - 1, 0)], chs[i]))
            if i < len(chs) - 1:
                blocks.append(nn.Upsample(scale_factor=2.0, mode="nearest"))
                blocks.append(nn.Conv2d(chs[i], chs[i], 3, padding=1))
        self.blocks = nn.Sequential(*blocks)
        self.norm_out = _norm(chs[-1])
        self.patchify = cfg.vq_patchify
        self.conv_out = nn.Conv2d(chs[-1], 3 * self.patchify**2, 3, padding=1)

    def forward(self, z: Tensor) -> Tensor:
        h = self.blocks(self.mid(self.conv_in(z)))
        out = self.conv_out(F.silu(self.norm_out(h)))
        return F.pixel_shuffle(out, self.patchify) if self.patchify > 1 else out


class VQVAE(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.quant_conv = nn.Conv2d(cfg.vq_z_channels, cfg.codebook_dim, 1)
        self.codebook = nn.Embedding(cfg.codebook_size, cfg.codebook_dim)
        self.post_quant_conv = nn.Conv2d(cfg.codebook_dim, cfg.vq_z_channels, 1)
        self.decoder = Decoder(cfg)

    # ----------------------------------------------------------- differentiable parts
    def quantize(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """z (B, c, h, w) -> (straight-through z_q, ids (B, h*w), VQ loss)."""
        z = F.normalize(z.float(), dim=1)
        codes = F.normalize(self.codebook.weight.float(), dim=1)
        flat = z.permute(0, 2, 3, 1).reshape(-1, z.shape[1])  # (B*h*w, c)
        ids = (flat @ codes.T).argmax(-1)
        zq = codes[ids].view(z.shape[0], z.shape[2], z.shape[3], -1).permute(0, 3, 1, 2)
        loss = F.mse_loss(zq, z.detach()) + 0.25 * F.mse_loss(z, zq.detach())
        zq = z + (zq - z).detach()
        return zq, ids.view(z.shape[0], -1), loss

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """x in [-1, 1], (B, 3, H, W) -> (reconstruction, ids, VQ loss)."""
        zq, ids, loss = self.quantize(self.quant_conv(self.encoder(x.to(self.quant_conv.weight.dtype))))
        return self.decode_latent(zq), ids, loss

    def decode_latent(self, zq: Tensor) -> Tensor:
        return self.decoder(self.post_quant_conv(zq.to(self.post_quant_conv.weight.dtype)))

    # ----------------------------------------------------------- uint8 interface
    def prepare(self, images: Tensor) -> Tensor:
        """uint8 (B, H, W, 3) -> float (B, 3, H', W') in [-1, 1] at the model's size."""
        if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 of shape (B, H, W, 3), got {tuple(images.shape)} {images.dtype}")
        H, W = self.cfg.image_height, self.cfg.image_width
        h, w = images.shape[1:3]
        check_image_size(self.cfg, h, w)
        x = images.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        if (h, w) != (H, W):
            x = F.interpolate(x, size=(H, W), mode="bilinear", antialias=True, align_corners=False)
        return x

    @torch.no_grad()
    def encode(self, images: Tensor) -> Tensor:
        """uint8 RGB (B, H, W, 3) -> token ids (B, tokens_per_frame), row-major over the grid."""
        x = self.prepare(images).to(self.quant_conv.weight.device, self.quant_conv.weight.dtype)
        _, ids, _ = self.quantize(self.quant_conv(self.encoder(x)))
        return ids

    @torch.no_grad()
    def decode(self, ids: Tensor) -> Tensor:
        """token ids (B, tokens_per_frame) -> uint8 RGB (B, H, W, 3)."""
        gh, gw = self.cfg.grid_hw
        if ids.dim() != 2 or ids.shape[1] != gh * gw:
            raise ValueError(f"visual tokens must have shape (B, {gh * gw}), got {tuple(ids.shape)}")
        if int(ids.min()) < 0 or int(ids.max()) >= self.cfg.codebook_size:
            raise ValueError(f"visual token ids must lie in [0, {self.cfg.codebook_size})")
        codes = F.normalize(self.codebook.weight.float(), dim=1)[ids.to(self.codebook.weight.device)]
        zq = codes.view(ids.shape[0], gh, gw, -1).permute(0, 3, 1, 2)
        x = self.decode_latent(zq).float()
        return ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 1).cpu()
