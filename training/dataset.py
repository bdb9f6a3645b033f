"""Scenes for training: logs -> VQ tokens, soft action labels and decision labels, one ``.npz``
per split in the run directory (``scenes_<split>.npz``).

    python -m training.dataset --logs data/logs --run runs/default
    python -m training.dataset --logs data/logs data/dagger/v2 --run runs/v4   # several roots, one set
    python -m training.dataset --logs data/dagger/v4 --run runs/v5 --append    # one more, to scenes there
    python -m training.dataset --run runs/v5 --relabel                         # action labels made again

Per scene (ego frame at the scene's time): the context frames' and the future frames' VQ tokens,
the ego state (vx, vy, ax, ay, yaw rate), the navigation command, the log's 40 future poses, its
accelerations and their soft action labels, the winner-take-all decision label (scored on the 64
decisions nearest the log, see ``scoring.label_decision``) and the log's own PDMS; and which of
the ``--logs`` roots it came from (``source``, an index into ``sources``), for ``train --mix``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from model_core import ActionTokenizer, DecisionVocabulary, ModelConfig
from model_core.layouts import NAV_COMMANDS
from model_core.vision import VQVAE

from .log_format import SPLITS, Episode, episodes, scene_at
from .scoring import ScoringScene, label_decision, score

LABEL_CANDIDATES = 64


def scene_records(ep: Episode, cfg: ModelConfig):
    every = round(cfg.future_frame_interval_s / 0.5)
    for f in range(len(ep.frame_steps)):
        rec = scene_at(
            ep,
            f,
            n_context=cfg.n_context_frames,
            future_every=every,
            n_future=cfg.n_future_frames,
            horizon_steps=cfg.n_action_tokens,
        )
        if rec is not None and not rec.crashed_ahead:  # a future that crashes is no label
            yield rec


def _label_episode(args: tuple[str, str]) -> dict:
    path, preset = args
    cfg = ModelConfig.from_name(preset)
    tok, vocab = ActionTokenizer(cfg), DecisionVocabulary(cfg)
    ep = Episode.load(path)
    rows: dict[str, list] = {
        k: []
        for k in ("frame", "ctx", "fut", "ego", "command", "future", "accel", "ids", "weights", "decision", "log_pdms")
    }
    for rec in scene_records(ep, cfg):
        scene = ScoringScene.from_record(rec)
        acc, ids, w = action_labels(tok, rec.future, rec.velocity)
        label, _ = label_decision(vocab, scene, float(np.hypot(*rec.velocity)), LABEL_CANDIDATES)
        rows["frame"].append(rec.frame)
        rows["ctx"].append(rec.context_frames)
        rows["fut"].append(rec.future_frames)
        rows["ego"].append([*rec.velocity, *rec.acceleration, rec.yaw_rate])
        rows["command"].append(NAV_COMMANDS.index(rec.command))
        rows["future"].append(rec.future)
        rows["accel"].append(acc)
        rows["ids"].append(ids)
        rows["weights"].append(w)
        rows["decision"].append(label)
        rows["log_pdms"].append(float(score(rec.future, scene)["pdms"][0]))
    return {"episode": Path(path).stem, **{k: np.asarray(v) for k, v in rows.items()}}


def action_labels(tok: ActionTokenizer, future: np.ndarray, velocity) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scene's future (40, 3) and velocity -> accelerations (40, 2) within the grid, soft-label
    ids (40, 4) and weights (40, 4)."""
    acc = tok.trajectory_to_accelerations(future, velocity)
    ids, w = tok.soft_labels(torch.from_numpy(acc))
    return acc, ids.numpy(), w.numpy()


def _relabel_chunk(args: tuple[np.ndarray, np.ndarray, str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    future, velocity, preset = args
    tok = ActionTokenizer(ModelConfig.from_name(preset))
    out = [action_labels(tok, f, v) for f, v in zip(future, velocity, strict=True)]
    return tuple(np.stack(x) for x in zip(*out, strict=True))


def relabel(path: Path, cfg: ModelConfig, workers: int) -> int:
    """Recompute a scenes file's action labels (``accel``, ``ids``, ``weights``) from its futures
    and velocities, in place, with the tokenizer as it encodes now (frames, decisions and the rest
    are kept: their tokens take far longer to make). Returns how many scenes' labels changed."""
    with np.load(path) as z:
        data = dict(z)
    chunks = np.array_split(np.arange(len(data["frame"])), max(1, workers * 8))
    jobs = [(data["future"][c], data["ego"][c, :2], cfg.name) for c in chunks if len(c)]
    with mp.get_context("spawn").Pool(workers) as pool:
        parts = pool.map(_relabel_chunk, jobs)
    acc, ids, w = (np.concatenate(x) for x in zip(*parts, strict=True))
    changed = int((np.abs(acc - data["accel"]) > 1e-6).any(axis=(1, 2)).sum())
    data.update(
        accel=acc.astype(data["accel"].dtype),
        ids=ids.astype(data["ids"].dtype),
        weights=w.astype(data["weights"].dtype),
    )
    np.savez(path, **data)
    return changed


def encode_episode_frames(vq: VQVAE, ep: Episode, batch: int = 64) -> np.ndarray:
    out = []
    with torch.inference_mode():
        for i in range(0, len(ep.frames), batch):
            out.append(vq.encode(torch.from_numpy(ep.frames[i : i + batch])).numpy())
    return np.concatenate(out).astype(np.int16)


def build_split(
    logs: list[str], run: Path, split: str, cfg: ModelConfig, vq: VQVAE, workers: int, append: bool = False
) -> Path:
    """The split's scenes from every root in ``logs``; with ``append``, added to the run's existing
    scenes of that split as further sources (the VQ-VAE must be the one that built them)."""
    paths = [(k, p) for k, root in enumerate(logs) for p in episodes(root, split)]
    with mp.get_context("spawn").Pool(workers) as pool:
        labelled = pool.map(_label_episode, [(str(p), cfg.name) for _, p in paths])
    parts: dict[str, list] = {}
    for (source, p), lab in zip(paths, labelled, strict=True):
        if len(lab["frame"]) == 0:
            continue
        tokens = encode_episode_frames(vq, Episode.load(p))
        n = len(lab["frame"])
        parts.setdefault("episode", []).append(np.array([lab["episode"]] * n))
        parts.setdefault("source", []).append(np.full(n, source, dtype=np.int16))
        parts.setdefault("ctx_tokens", []).append(tokens[lab["ctx"]])
        parts.setdefault("fut_tokens", []).append(tokens[lab["fut"]])
        for k in ("frame", "ego", "command", "future", "accel", "ids", "weights", "decision", "log_pdms"):
            parts.setdefault(k, []).append(lab[k])
    data = {k: np.concatenate(v) for k, v in parts.items()}
    data["sources"] = np.array([str(root) for root in logs])
    out = run / f"scenes_{split}.npz"
    if append and out.exists():
        with np.load(out) as z:
            old = dict(z)
        data["source"] = data["source"] + len(old["sources"])
        data = {k: np.concatenate([old[k], data[k]]) for k in data}
    np.savez(out, **data)
    counts = ", ".join(f"{root}: {int((data['source'] == k).sum())}" for k, root in enumerate(data["sources"]))
    print(f"{split}: {len(data['frame'])} scenes ({counts}) -> {out}")
    return out


def load_vq(cfg: ModelConfig, run: Path) -> VQVAE:
    vq = VQVAE(cfg)
    vq.load_state_dict(load_file(str(run / "vq.safetensors")))
    return vq.eval()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=["data/logs"], help="log roots (log_format.py's format), pooled")
    ap.add_argument("--run", default="runs/default")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--splits", nargs="*", default=list(SPLITS))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--append", action="store_true", help="add these roots to the run's existing scenes")
    ap.add_argument(
        "--relabel", action="store_true", help="recompute the run's scenes' action labels in place (no --logs read)"
    )
    args = ap.parse_args(argv)
    run = Path(args.run)
    cfg = ModelConfig.from_name(args.preset)
    if args.relabel:
        for split in args.splits:
            path = run / f"scenes_{split}.npz"
            print(f"{split}: {relabel(path, cfg, args.workers)} scenes relabelled -> {path}")
        return
    vq = load_vq(cfg, run)
    for split in args.splits:
        build_split(args.logs, run, split, cfg, vq, args.workers, args.append)


if __name__ == "__main__":
    main()
