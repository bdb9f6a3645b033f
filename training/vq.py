"""Stage 0: the VQ-VAE image tokenizer on the logged camera frames.

    python -m training.vq --logs data/logs --run runs/default --steps 1500

L1 + L2 reconstruction (pixels of lane markings and vehicles weighted 21x against the empty
background) plus the VQ codebook/commitment losses, AdamW, bf16 autocast on CPU,
resumable from ``<run>/vq_state.pt``; the loss curve goes to ``<run>/vq.jsonl``. Dead codes are
restarted from the current batch's encodings every 100 steps, so the codebook stays in use.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from model_core import ModelConfig
from model_core.model import init_parameters
from model_core.vision import VQVAE

from .common import RunLog, cosine_lr, load_state, save_state, seed_everything
from .configs import VQConfig, add_flags, from_flags
from .log_format import Episode, episodes

FOREGROUND_WEIGHT = 20.0
BACKGROUND = 100 / 127.5 - 1  # highway-env's grey, in [-1, 1]


def load_frames(logs: str, split: str) -> np.ndarray:
    return np.concatenate([Episode.load(p).frames for p in episodes(logs, split)])


def reconstruction_stats(vq: VQVAE, frames: np.ndarray, batch: int = 64) -> dict:
    """PSNR of reconstructions and codebook usage over a set of frames."""
    mse, used = [], set()
    with torch.inference_mode():
        for i in range(0, len(frames), batch):
            x = torch.from_numpy(frames[i : i + batch])
            target = (vq.prepare(x) + 1) * 127.5  # the frames at the model's size, (B, 3, H, W)
            ids = vq.encode(x)
            rec = vq.decode(ids).permute(0, 3, 1, 2).float()
            used.update(ids.flatten().tolist())
            mse.append(((rec - target) ** 2).mean((1, 2, 3)))
    mse_all = torch.cat(mse)
    psnr = (10 * torch.log10(255.0**2 / mse_all.clamp_min(1e-6))).mean()
    return {"psnr_db": float(psnr), "codes_used": len(used), "codebook": vq.cfg.codebook_size}


def train_vq(
    cfg: ModelConfig, logs: str, run: Path, steps: int, batch: int = 24, lr: float = 4e-4, seed: int = 0
) -> VQVAE:
    seed_everything(seed)
    frames = load_frames(logs, "train")
    print(f"VQ-VAE: {len(frames)} training frames")
    vq = VQVAE(cfg)
    init_parameters(vq, seed, cfg.n_layers)
    opt = torch.optim.AdamW(vq.parameters(), lr=lr, betas=(0.9, 0.95), weight_decay=0.0)
    state_path = run / "vq_state.pt"
    start = 0
    if (st := load_state(state_path)) is not None:
        vq.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        start = st["step"]
        print(f"resuming VQ-VAE at step {start}")
    log = RunLog(run, "vq", steps)
    rng = np.random.default_rng(seed + start)
    vq.train()
    for step in range(start, steps):
        for g in opt.param_groups:
            g["lr"] = cosine_lr(step, steps, lr, 50)
        x = torch.from_numpy(frames[rng.integers(0, len(frames), batch)]).permute(0, 3, 1, 2).float() / 127.5 - 1
        with torch.autocast("cpu", dtype=torch.bfloat16):
            rec, ids, vq_loss = vq(x)
        rec = rec.float()
        # the frames are mostly empty background: weight the pixels that carry the scene (lane
        # markings, vehicles) so the codebook spends itself on them
        w = 1.0 + FOREGROUND_WEIGHT * ((x - BACKGROUND).abs().amax(1, keepdim=True) > 0.08).float()
        err = rec - x
        loss = (w * (err.abs() + err.pow(2))).mean() / w.mean() + vq_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vq.parameters(), 1.0)
        opt.step()
        if (step + 1) % 100 == 0:
            restart_dead_codes(vq, x)
        if (step + 1) % 25 == 0 or step == start:
            used = len(torch.unique(ids))
            log.write(step + 1, loss=loss.item(), vq=vq_loss.item(), codes_in_batch=used)
        if (step + 1) % 250 == 0 or step + 1 == steps:
            save_state(state_path, model=vq.state_dict(), opt=opt.state_dict(), step=step + 1)
    vq.eval()
    return vq


@torch.no_grad()
def restart_dead_codes(vq: VQVAE, x: torch.Tensor) -> int:
    """Codes no encoding of this batch picked are moved onto random encodings of it."""
    z = F.normalize(vq.quant_conv(vq.encoder(x)).float(), dim=1).permute(0, 2, 3, 1).reshape(-1, vq.cfg.codebook_dim)
    codes = F.normalize(vq.codebook.weight.float(), dim=1)
    used = torch.zeros(len(codes), dtype=torch.bool)
    used[(z @ codes.T).argmax(-1)] = True
    dead = (~used).nonzero().squeeze(-1)
    if len(dead):
        pick = torch.randint(0, len(z), (len(dead),))
        vq.codebook.weight.data[dead] = z[pick] + 0.01 * torch.randn(len(dead), z.shape[1])
    return len(dead)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(ap, VQConfig)
    args = from_flags(VQConfig, ap.parse_args(argv))
    run = Path(args.run)
    run.mkdir(parents=True, exist_ok=True)
    cfg = ModelConfig.from_name(args.preset)
    vq = train_vq(cfg, args.logs, run, args.steps, args.batch, seed=args.seed)
    save_file({k: v.contiguous() for k, v in vq.state_dict().items()}, str(run / "vq.safetensors"))
    stats = reconstruction_stats(vq, load_frames(args.logs, "val")[:512])
    print(f"VQ-VAE validation: {stats}")
    (run / "vq_eval.json").write_text(json.dumps(stats, indent=1))


if __name__ == "__main__":
    main()
