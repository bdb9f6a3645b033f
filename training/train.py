"""The transformer's training stages (paper section 3.1, "Training schedule"), at small scale.

    python -m training.train --run runs/default --stage 1   # visual pretraining
    python -m training.train --run runs/default --stage 2   # joint vision + action
    python -m training.train --run runs/default --stage 3   # policy fine-tuning with LoRA
    python -m training.train --run runs/default --stage all --out checkpoints/stage3

Stage 1: world and world-policy tasks, actions teacher-forced, vision loss only.
Stage 2: world, world-policy (now with its action loss) and policy tasks, every loss.
Stage 3: policy task only, LoRA adapters (rank 16) on every backbone projection, heads trainable.
Losses (paper eq. for L): visual-token CE over all editable positions; action-token CE against
the soft labels; acceleration regression (L1) through mode-aware decoding (the distribution
renormalised on its selected mode, differentiable); trajectory regression (L1, metres) after
integrating those accelerations from the current velocity; factorised x/y position CE at every
action position; special-token CE (the navigation command, predicted at the ego token, which
cannot see it); decision CE at the decision query. Corruption: uniform replacement inside each
vocabulary (no mask token), a random share of visual positions, a causal suffix of actions.
bf16 autocast on CPU, AdamW, cosine schedule, seeds fixed, resumable, loss curves in
``<run>/stage<k>.jsonl``. ``--init`` starts the first stage from given weights (to go on training
a model on more data, e.g. DAgger logs), ``--mix`` draws set shares of the scenes from each
data source.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import Tensor

from model_core import ActionTokenizer, ModelConfig, build_model, save_checkpoint
from model_core.layouts import Special, policy_layout, world_layout, world_policy_layout
from model_core.model import DiscreteWAM

from .common import BRAKE_MPS2, RunLog, cosine_lr, load_state, save_state, seed_everything
from .lora import ADAPTER_CONFIG, add_lora, remove_lora

STAGES = {
    1: {"tasks": {"world": 0.75, "world_policy": 0.25}, "losses": "vision", "lr": 1e-3, "lora": False},
    2: {"tasks": {"world": 0.25, "world_policy": 0.15, "policy": 0.6}, "losses": "all", "lr": 6e-4, "lora": False},
    3: {"tasks": {"policy": 1.0}, "losses": "all", "lr": 5e-4, "lora": True},
}
BATCH = {"policy": 8, "world": 4, "world_policy": 2}
WEIGHTS = {"v": 1.0, "a": 1.0, "acc": 0.2, "traj": 0.05, "pos": 0.1, "s": 0.1, "dec": 0.5}


class Scenes:
    """A split's scenes (``dataset.py``) as tensors."""

    def __init__(self, path: Path) -> None:
        z = np.load(path)
        self.n = len(z["frame"])
        self.ctx = torch.from_numpy(z["ctx_tokens"].astype(np.int64)).flatten(1)  # (S, F * N)
        self.fut = torch.from_numpy(z["fut_tokens"].astype(np.int64))  # (S, H, N)
        self.ego = torch.from_numpy(z["ego"]).float()
        self.command = torch.from_numpy(z["command"]).long()
        self.future = torch.from_numpy(z["future"]).float()
        self.accel = torch.from_numpy(z["accel"]).float()
        self.ids = torch.from_numpy(z["ids"].astype(np.int64))
        self.weights = torch.from_numpy(z["weights"]).float()
        self.decision = torch.from_numpy(z["decision"].astype(np.int64))
        source = z["source"] if "source" in z else np.zeros(self.n)
        self.source = torch.from_numpy(source.astype(np.int64))
        self.sources = [str(x) for x in z["sources"]] if "sources" in z else ["logs"]

    def braking(self) -> Tensor:
        """Scenes whose future brakes: a mean longitudinal acceleration below -BRAKE_MPS2 over 4 s."""
        return self.accel[:, :, 0].mean(1) < -BRAKE_MPS2

    def sampling_weights(self, mix: list[float] | None, brake_weight: float = 1.0) -> Tensor | None:
        """Per-scene weights that draw a share ``mix[k]`` of the scenes from source k (``--logs``
        order in ``dataset.py``), uniformly within it; None (uniform over all) without a mix.
        ``brake_weight``: within each source, a braking scene (``braking``) is drawn that many
        times as often as another (the logs brake in 3% of their scenes)."""
        if mix is None and brake_weight == 1.0:
            return None
        if brake_weight <= 0:
            raise ValueError(f"--brake-weight must be positive, got {brake_weight}")
        factor = torch.where(self.braking(), brake_weight, 1.0).double()
        if mix is None:
            return factor
        if len(mix) != len(self.sources):
            raise ValueError(f"--mix has {len(mix)} shares for {len(self.sources)} sources {self.sources}")
        counts = torch.zeros(len(mix), dtype=torch.float64).index_add_(0, self.source, factor)
        empty = [self.sources[k] for k, share in enumerate(mix) if share > 0 and counts[k] == 0]
        if empty:
            raise ValueError(f"--mix asks for scenes from {empty}, which has none")
        share = torch.tensor(mix, dtype=torch.float64) / sum(mix)
        return (share / counts.clamp(min=1))[self.source] * factor


# ----------------------------------------------------------------------------- corruption
def corrupt_uniform(tokens: Tensor, vocab: int, gen: torch.Generator) -> Tensor:
    """Each row: a uniform share gamma of positions replaced by uniform random tokens."""
    B, N = tokens.shape
    gamma = torch.rand(B, 1, generator=gen)
    order = torch.rand(B, N, generator=gen).argsort(-1).argsort(-1)  # a random rank per position
    hit = order < (gamma * N).floor()
    return torch.where(hit, torch.randint(0, vocab, (B, N), generator=gen), tokens)


def corrupt_suffix(tokens: Tensor, vocab: int, gen: torch.Generator, full: float = 0.0) -> Tensor:
    """Each row: the first floor((1 - gamma) H) tokens clean, the rest uniform random; gamma is
    uniform on [0, 1], and 1 (every token corrupted) for a share ``full`` of the rows."""
    B, H = tokens.shape
    gamma = torch.where(torch.rand(B, 1, generator=gen) < full, 1.0, torch.rand(B, 1, generator=gen))
    keep = ((1 - gamma) * H).floor()
    hit = torch.arange(H)[None] >= keep
    return torch.where(hit, torch.randint(0, vocab, (B, H), generator=gen), tokens)


# ----------------------------------------------------------------------------- sequences
TASK = {"policy": Special.TASK_POLICY, "world": Special.TASK_WORLD, "world_policy": Special.TASK_WORLD_POLICY}


def context_payloads(mode: str, frames: Tensor, ego: Tensor, nav: Tensor) -> dict[str, Tensor]:
    """The context segments' payloads of a task: frame tokens (B, F * N), ego states (B, 5) and
    navigation token ids (B,)."""
    task = torch.full((len(frames), 1), int(TASK[mode]), device=frames.device)
    return {"task": task, "frames": frames, "ego": ego, "nav": nav[:, None]}


def forward(model: DiscreteWAM, layout, payloads: dict) -> Tensor:
    """Hidden states (B, T, d) of a whole training sequence of ``layout`` from its payloads."""
    x = model.embed_segments(layout, payloads)
    return model.hidden(x, layout.positions(), layout.mask())


# ----------------------------------------------------------------------------- losses
def soft_ce(logits: Tensor, target: Tensor) -> Tensor:
    return -(target * F.log_softmax(logits.float(), -1)).sum(-1).mean()


def position_targets(values: Tensor, lo: float, res: float, n: int) -> Tensor:
    """(...,) metres -> (..., n) two-bin linear soft labels (clipped to the range)."""
    u = ((values - lo) / res - 0.5).clamp(0, n - 1)
    i0 = u.floor().long().clamp(max=n - 2)
    frac = (u - i0).clamp(0, 1)
    out = torch.zeros(*values.shape, n)
    out.scatter_(-1, i0[..., None], (1 - frac)[..., None])
    out.scatter_add_(-1, (i0 + 1)[..., None], frac[..., None])
    return out


class Trainer:
    def __init__(self, cfg: ModelConfig, model: DiscreteWAM, data: Scenes, seed: int, full_noise: float = 0.0) -> None:
        self.cfg, self.model, self.data = cfg, model, data
        self.full_noise = full_noise  # the policy task's share of rows with every action token corrupted
        self.tok = ActionTokenizer(cfg)
        self.layouts = {
            "policy": policy_layout(cfg),
            "world": world_layout(cfg),
            "world_policy": world_policy_layout(cfg, dual=True),
        }
        self.gen = torch.Generator().manual_seed(seed)
        self.hard = torch.gather(data.ids, -1, data.weights.argmax(-1, keepdim=True)).squeeze(-1)  # (S, 40)

    def _context(self, mode: str, idx: Tensor) -> dict:
        d = self.data
        return context_payloads(mode, d.ctx[idx], d.ego[idx], int(Special.NAV_LEFT) + d.command[idx])

    def _forward(self, mode: str, payloads: dict) -> Tensor:
        return forward(self.model, self.layouts[mode], payloads)

    def policy(self, idx: Tensor, losses: str) -> dict[str, Tensor]:
        d, m, L, cfg = self.data, self.model, self.layouts["policy"], self.cfg
        p = self._context("policy", idx)
        p["decision_query"] = torch.full((len(idx), 1), int(Special.DECISION_QUERY))
        p["decision"] = d.decision[idx][:, None]
        p["actions"] = corrupt_suffix(self.hard[idx], cfg.action_vocab, self.gen, self.full_noise)
        h = self._forward("policy", p)
        ha = h[:, L.span("actions")]
        logits = m.logits(m.action_head, ha)
        target = torch.zeros(len(idx), cfg.n_action_tokens, cfg.action_vocab).scatter_add_(
            -1, d.ids[idx], d.weights[idx]
        )
        out = {"a": soft_ce(logits, target)}
        if losses == "vision":
            return out
        out["dec"] = F.cross_entropy(m.logits(m.decision_head, h[:, L.starts["decision_query"]]), d.decision[idx])
        out["s"] = F.cross_entropy(m.logits(m.special_head, h[:, L.starts["ego"]]), p["nav"][:, 0])
        # mode-aware decoding: the support is chosen without gradient, the renormalised
        # expectation inside it is differentiable
        acc = self.tok.mode_aware(logits.softmax(-1), iters=6).float()  # (B, 40, 2)
        out["acc"] = F.l1_loss(acc, d.accel[idx])
        poses = self.tok.integrate(acc, d.ego[idx, :2])
        out["traj"] = F.l1_loss(poses[..., :2], d.future[idx, :, :2])
        fut = d.future[idx]
        tx = position_targets(fut[..., 0], cfg.pos_x_range[0], cfg.pos_resolution, cfg.n_pos_x)
        ty = position_targets(fut[..., 1], cfg.pos_y_range[0], cfg.pos_resolution, cfg.n_pos_y)
        out["pos"] = soft_ce(m.logits(m.pos_x_head, ha), tx) + soft_ce(m.logits(m.pos_y_head, ha), ty)
        return out

    def world(self, idx: Tensor, losses: str) -> dict[str, Tensor]:
        d, m, L, cfg = self.data, self.model, self.layouts["world"], self.cfg
        p = self._context("world", idx)
        p["actions"] = (d.ids[idx], d.weights[idx])  # teacher-forced, the exact soft mixture
        clean = d.fut[idx].flatten(1)
        p["future"] = corrupt_uniform(clean, cfg.codebook_size, self.gen)
        h = self._forward("world", p)
        logits = m.logits(m.vision_head, h[:, L.span("future")])
        return {"v": F.cross_entropy(logits.flatten(0, 1), clean.flatten())}

    def world_policy(self, idx: Tensor, losses: str) -> dict[str, Tensor]:
        d, m, L, cfg = self.data, self.model, self.layouts["world_policy"], self.cfg
        H, na = cfg.n_future_frames, cfg.actions_per_frame
        p = self._context("world_policy", idx)
        noisy_actions = corrupt_suffix(self.hard[idx], cfg.action_vocab, self.gen)
        v_loss, a_loss = [], []
        for h in range(H):
            sl = slice(h * na, (h + 1) * na)
            p[f"A{h}"] = (d.ids[idx, sl], d.weights[idx, sl])
            p[f"V{h}"] = d.fut[idx, h]
            p[f"noisy_A{h}"] = noisy_actions[:, sl]
            p[f"noisy_V{h}"] = corrupt_uniform(d.fut[idx, h], cfg.codebook_size, self.gen)
        hid = self._forward("world_policy", p)
        for h in range(H):
            v_logits = m.logits(m.vision_head, hid[:, L.span(f"noisy_V{h}")])
            v_loss.append(F.cross_entropy(v_logits.flatten(0, 1), d.fut[idx, h].flatten()))
            if losses != "vision":
                sl = slice(h * na, (h + 1) * na)
                target = torch.zeros(len(idx), na, cfg.action_vocab)
                target.scatter_add_(-1, d.ids[idx, sl], d.weights[idx, sl])
                a_loss.append(soft_ce(m.logits(m.action_head, hid[:, L.span(f"noisy_A{h}")]), target))
        out = {"v": torch.stack(v_loss).mean()}
        if a_loss:
            out["a"] = torch.stack(a_loss).mean()
        return out


# ----------------------------------------------------------------------------- running a stage
def run_stage(
    stage: int,
    cfg: ModelConfig,
    run: Path,
    steps: int,
    seed: int,
    init: Path | None = None,
    mix=None,
    full_noise: float = 0.0,
    brake_weight: float = 1.0,
) -> dict:
    """Train one stage from the previous stage's weights (stage 1: from the VQ-VAE), or from the
    full weights ``init`` (to go on training a model on new data); ``mix``: shares of the
    scenes drawn from each data source; ``full_noise``: the policy task's share of rows whose
    every action token is corrupted (``corrupt_suffix``); ``brake_weight``: how much more often a
    braking scene is drawn (``Scenes.sampling_weights``)."""
    spec = STAGES[stage]
    seed_everything(seed + stage)
    model = build_model(cfg, seed=seed)
    source = init or run / ("vq.safetensors" if stage == 1 else f"stage{stage - 1}.safetensors")
    state = load_file(str(source))
    if stage == 1 and init is None:
        model.vq.load_state_dict(state)
    else:
        model.load_state_dict(state)
    model.train()
    model.vq.requires_grad_(False)
    wrapped = add_lora(model, seed) if spec["lora"] else {}
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=spec["lr"], betas=(0.9, 0.95), weight_decay=0.01)
    trainer = Trainer(cfg, model, Scenes(run / "scenes_train.npz"), seed + stage, full_noise)
    weights = trainer.data.sampling_weights(mix, brake_weight)
    state_path = run / f"stage{stage}_state.pt"
    start = 0
    if (st := load_state(state_path)) is not None:
        model.load_state_dict(st["model"], strict=False)
        opt.load_state_dict(st["opt"])
        trainer.gen.set_state(st["gen"])
        start = st["step"]
        print(f"resuming stage {stage} at step {start}")
    log = RunLog(run, f"stage{stage}", steps)
    tasks, probs = list(spec["tasks"]), torch.tensor(list(spec["tasks"].values()))
    rng = torch.Generator().manual_seed(seed * 1000 + stage * 7 + start)
    running: dict[str, float] = {}
    t0 = time.time()
    for step in range(start, steps):
        for g in opt.param_groups:
            g["lr"] = cosine_lr(step, steps, spec["lr"], 30)
        task = tasks[int(torch.multinomial(probs, 1, generator=rng))]
        if weights is None:
            idx = torch.randint(0, trainer.data.n, (BATCH[task],), generator=rng)
        else:
            idx = torch.multinomial(weights, BATCH[task], replacement=True, generator=rng)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            parts = getattr(trainer, task)(idx, spec["losses"])
        loss = sum(WEIGHTS[k] * v for k, v in parts.items())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        for k, v in parts.items():
            key, value = f"{task}.{k}", v.item()
            running[key] = 0.9 * running.get(key, value) + 0.1 * value
        if (step + 1) % 20 == 0 or step + 1 == steps:
            log.write(step + 1, lr=opt.param_groups[0]["lr"], **running)
        if (step + 1) % 200 == 0 or step + 1 == steps:
            save_state(
                state_path, model=model.state_dict(), opt=opt.state_dict(), step=step + 1, gen=trainer.gen.get_state()
            )
    model.eval()
    adapter = remove_lora(model, wrapped) if wrapped else None
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(run / f"stage{stage}.safetensors"))
    if adapter is not None:
        save_file({k: v.contiguous() for k, v in adapter.items()}, str(run / f"stage{stage}_adapter.safetensors"))
    out = {"stage": stage, "steps": steps, "seconds": time.time() - t0, "final": running}
    if init is not None:
        out["init"] = str(init)
    if mix is not None:
        out["mix"] = dict(zip(trainer.data.sources, mix, strict=True))
    if full_noise:
        out["full_noise"] = full_noise
    if brake_weight != 1.0:
        out["brake_weight"] = brake_weight
    return out


def export(cfg: ModelConfig, run: Path, out: Path, card: dict) -> Path:
    """The default checkpoint: stage-2 base weights + the stage-3 LoRA adapter (merged at load),
    stage-3 heads, bf16."""
    model = build_model(cfg)
    model.load_state_dict(load_file(str(run / "stage3.safetensors")))
    adapter = load_file(str(run / "stage3_adapter.safetensors"))
    return save_checkpoint(
        model,
        out,
        dtype=torch.bfloat16,
        card=card,
        adapter=adapter,
        adapter_config=ADAPTER_CONFIG,
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="runs/default")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--stage", default="all", choices=["1", "2", "3", "all"])
    ap.add_argument(
        "--steps", type=int, nargs=3, default=[300, 3000, 1500], help="steps of stages 1, 2, 3 (the default's recipe)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="after stage 3, write the checkpoint here")
    ap.add_argument("--init", default=None, help="start the first stage run from these full weights (.safetensors)")
    ap.add_argument("--mix", type=float, nargs="+", default=None, help="shares of scenes from each data source")
    ap.add_argument(
        "--full-noise",
        type=float,
        default=0.0,
        help="share of the policy task's rows with every action token corrupted (gamma = 1), the state "
        "plan() starts from; otherwise gamma is uniform and the first tokens are nearly always clean",
    )
    ap.add_argument(
        "--brake-weight",
        type=float,
        default=1.0,
        help="draw the scenes whose future brakes (mean below -0.5 m/s^2 over 4 s) this many times as often",
    )
    args = ap.parse_args(argv)
    run = Path(args.run)
    cfg = ModelConfig.from_name(args.preset)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    stages = [1, 2, 3] if args.stage == "all" else [int(args.stage)]
    report_path = run / "train_report.json"
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    for k, s in enumerate(stages):
        init = Path(args.init) if args.init and k == 0 else None
        report[f"stage{s}"] = run_stage(
            s, cfg, run, args.steps[s - 1], args.seed, init, args.mix, args.full_noise, args.brake_weight
        )
        report_path.write_text(json.dumps(report, indent=1))
    if args.out and 3 in stages:
        export(cfg, run, Path(args.out), {"name": f"discrete-wam-{cfg.name}", "trained": True, "training": report})
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
