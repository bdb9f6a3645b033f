"""Checkpoint directories: ``config.json``, safetensors weights, ``MANIFEST.json``.

Layout of a checkpoint directory::

    config.json                    {"format_version", "preset", "model": ModelConfig, "card": {...}}
    model.safetensors              or, above the shard size, model-00001-of-0000N.safetensors ...
    model.safetensors.index.json   {"weight_map": {tensor name: shard file}} (sharded only)
    adapter_config.json            optional LoRA adapter: {"rank", "alpha", "targets": [...]}
    adapter_model.safetensors      "<weight name>.lora_A" (r, in), "<weight name>.lora_B" (out, r)
    MANIFEST.json                  {"files": {name: sha256}}

Loading verifies every hash, refuses pickle-based files outright, builds the model on the meta
device and assigns the memory-mapped tensors (``load_state_dict(assign=True)``, strict), so the
weights are held once. Every failure names the file at fault.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import shutil
import struct
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .config import CONFIG_VERSION, PRESETS, ModelConfig
from .model import DiscreteWAM, build_model

CONFIG_FILE = "config.json"
MANIFEST_FILE = "MANIFEST.json"
WEIGHTS_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
ADAPTER_CONFIG = "adapter_config.json"
ADAPTER_WEIGHTS = "adapter_model.safetensors"
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".pkl", ".pickle", ".ckpt")
DEFAULT_SHARD_BYTES = 2 * 1024**3


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message names the file."""


def sha256_file(path: Path, chunk: int = 8 * 1024 * 1024) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def save_checkpoint(
    model: DiscreteWAM,
    path: str | Path,
    *,
    dtype: torch.dtype | None = None,
    card: dict | None = None,
    shard_bytes: int = DEFAULT_SHARD_BYTES,
    adapter: dict[str, torch.Tensor] | None = None,
    adapter_config: dict | None = None,
) -> Path:
    """Write ``model`` (optionally cast to ``dtype``) as a checkpoint directory; returns its path."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    for stale in list(path.glob("model*.safetensors")) + [path / INDEX_FILE]:
        stale.unlink(missing_ok=True)
    state = {
        k: (v.to(dtype) if dtype is not None and v.is_floating_point() else v).contiguous().cpu()
        for k, v in model.state_dict().items()
    }
    shards: list[dict[str, torch.Tensor]] = [{}]
    size = 0
    for name, t in state.items():
        nbytes = t.numel() * t.element_size()
        if shards[-1] and size + nbytes > shard_bytes:
            shards.append({})
            size = 0
        shards[-1][name] = t
        size += nbytes
    files: list[str] = []
    if len(shards) == 1:
        save_file(shards[0], str(path / WEIGHTS_FILE), metadata={"format": "pt"})
        files.append(WEIGHTS_FILE)
    else:
        weight_map = {}
        for i, shard in enumerate(shards):
            fname = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
            save_file(shard, str(path / fname), metadata={"format": "pt"})
            files.append(fname)
            weight_map.update({k: fname for k in shard})
        (path / INDEX_FILE).write_text(json.dumps({"weight_map": weight_map}, indent=1))
        files.append(INDEX_FILE)
    cfg = model.cfg
    config = {
        "format_version": CONFIG_VERSION,
        "preset": cfg.name if cfg.name in PRESETS else None,
        "model": cfg.to_dict(),
        "card": card or {},
    }
    (path / CONFIG_FILE).write_text(json.dumps(config, indent=1))
    files.append(CONFIG_FILE)
    if adapter is not None:
        save_file({k: v.contiguous().cpu() for k, v in adapter.items()}, str(path / ADAPTER_WEIGHTS))
        (path / ADAPTER_CONFIG).write_text(json.dumps(adapter_config or {}, indent=1))
        files += [ADAPTER_WEIGHTS, ADAPTER_CONFIG]
    write_manifest(path, files)
    return path


def write_manifest(path: Path, files: list[str]) -> None:
    """The checkpoint's manifest: the sha256 of each of its files (its identity, ``checkpoint_hash``)."""
    manifest = {"files": {f: sha256_file(path / f) for f in sorted(files)}}
    (path / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1))


def copy_with_card(src: str | Path, dst: str | Path, card: dict) -> Path:
    """A saved checkpoint copied to ``dst`` (replaced where it exists) with another card in its
    config.json, its manifest made anew; the weights are the same files."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("copy_with_card needs another directory to write")
    files = list(json.loads((src / MANIFEST_FILE).read_text())["files"])
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for f in files:
        if f != CONFIG_FILE:
            shutil.copy2(src / f, dst / f)
    raw = json.loads((src / CONFIG_FILE).read_text())
    (dst / CONFIG_FILE).write_text(json.dumps({**raw, "card": card}, indent=1))
    write_manifest(dst, files)
    return dst


def checkpoint_hash(path: str | Path) -> str:
    """A short identity of a checkpoint: the sha256 of its manifest."""
    return sha256_file(Path(path) / MANIFEST_FILE)[:16]


def read_config(path: str | Path) -> tuple[ModelConfig, dict]:
    path = Path(path)
    cfile = path / CONFIG_FILE
    if not cfile.is_file():
        raise CheckpointError(f"{cfile}: missing")
    try:
        raw = json.loads(cfile.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{cfile}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(raw, dict):
        raise CheckpointError(f"{cfile}: must be a JSON object")
    version = raw.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= CONFIG_VERSION:
        raise CheckpointError(
            f"{cfile}: format_version: {version!r} is not a known version (this build reads 1 to {CONFIG_VERSION})"
        )
    preset = raw.get("preset")
    if preset is not None and preset not in PRESETS:
        raise CheckpointError(f"{cfile}: preset: unknown {preset!r}; known presets: {sorted(PRESETS)}")
    if not isinstance(raw.get("card", {}), dict):
        raise CheckpointError(f"{cfile}: card: must be an object")
    if "model" not in raw:
        raise CheckpointError(f"{cfile}: model: missing")
    try:
        cfg = ModelConfig.from_dict(ModelConfig.upgrade(raw["model"], version))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{cfile}: model: {e}") from None
    return cfg, raw


def verify_manifest(path: Path) -> dict[str, str]:
    mfile = path / MANIFEST_FILE
    if not mfile.is_file():
        raise CheckpointError(f"{mfile}: missing")
    for p in path.iterdir():
        if p.suffix in PICKLE_SUFFIXES:
            raise CheckpointError(f"{p}: pickle-based weight files are refused; use safetensors")
    try:
        files = json.loads(mfile.read_text())["files"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise CheckpointError(f"{mfile}: not a valid manifest") from None
    for name, digest in files.items():
        f = path / name
        if Path(name).name != name:
            raise CheckpointError(f"{mfile}: entry {name!r} is not a plain file name")
        if not f.is_file():
            raise CheckpointError(f"{f}: listed in the manifest but missing")
        if sha256_file(f) != digest:
            raise CheckpointError(f"{f}: sha256 does not match the manifest")
    return files


def _weight_files(path: Path, listed: dict[str, str]) -> list[str]:
    if (path / INDEX_FILE).is_file():
        try:
            weight_map = json.loads((path / INDEX_FILE).read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise CheckpointError(f"{path / INDEX_FILE}: not a valid index") from None
        names = sorted(set(weight_map.values()))
    else:
        names = [WEIGHTS_FILE]
    for n in names:
        if n not in listed:
            raise CheckpointError(f"{path / n}: weight file is not in the manifest")
    return names


SAFETENSORS_DTYPES = {
    "F64": torch.float64,
    "F32": torch.float32,
    "F16": torch.float16,
    "BF16": torch.bfloat16,
    "I64": torch.int64,
    "I32": torch.int32,
    "I16": torch.int16,
    "I8": torch.int8,
    "U8": torch.uint8,
    "BOOL": torch.bool,
}


def mmap_safetensors(path: Path) -> dict[str, torch.Tensor]:
    """Tensors of a safetensors file as views of a private (copy-on-write) memory map: nothing is
    copied, pages are read on first touch and shared with the page cache, so the weights are held
    once. Raises ValueError for a malformed file."""
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        if size < 8:
            raise ValueError("file too short")
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_COPY)
    (n,) = struct.unpack("<Q", mm[:8])
    if 8 + n > size:
        raise ValueError("header runs past the end of the file")
    header = json.loads(mm[8 : 8 + n])
    base = 8 + n
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype = SAFETENSORS_DTYPES[info["dtype"]]
        begin, end = info["data_offsets"]
        shape = info["shape"]
        count = 1
        for d in shape:
            count *= d
        if base + end > size or end - begin != count * torch.empty(0, dtype=dtype).element_size():
            raise ValueError(f"tensor {name!r} does not fit its data range")
        if count == 0:
            out[name] = torch.empty(shape, dtype=dtype)
        else:
            out[name] = torch.frombuffer(mm, dtype=dtype, count=count, offset=base + begin).view(shape)
    return out


def load_model(
    path: str | Path, device: str | torch.device = "cpu", dtype: torch.dtype | None = None
) -> tuple[DiscreteWAM, dict]:
    """Load a checkpoint directory into a ``DiscreteWAM``; returns (model, raw config.json)."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: checkpoint directory not found")
    listed = verify_manifest(path)
    cfg, raw = read_config(path)
    model = build_model(cfg, device="meta")
    expected = model.state_dict()
    state: dict[str, torch.Tensor] = {}
    for fname in _weight_files(path, listed):
        try:
            tensors = mmap_safetensors(path / fname)
        except Exception as e:  # a corrupt or truncated safetensors file
            raise CheckpointError(f"{path / fname}: cannot be read as safetensors ({type(e).__name__})") from None
        for key, t in tensors.items():
            if key not in expected:
                raise CheckpointError(f"{path / fname}: unexpected tensor {key!r}")
            if tuple(t.shape) != tuple(expected[key].shape):
                raise CheckpointError(
                    f"{path / fname}: tensor {key!r} has shape {tuple(t.shape)}, "
                    f"the config expects {tuple(expected[key].shape)}"
                )
            state[key] = t
    missing = sorted(set(expected) - set(state))
    if missing:
        files = ", ".join(str(path / f) for f in _weight_files(path, listed))
        raise CheckpointError(
            f"{files}: no weights for {missing[:5]}{' ...' if len(missing) > 5 else ''}, "
            f"which {path / CONFIG_FILE} asks for"
        )
    if (path / ADAPTER_WEIGHTS).is_file():
        if ADAPTER_WEIGHTS not in listed:
            raise CheckpointError(f"{path / ADAPTER_WEIGHTS}: adapter is not in the manifest")
        merge_lora(state, path)
    if dtype is not None or torch.device(device).type != "cpu":
        state = {
            k: v.to(device=device, dtype=dtype if dtype is not None and v.is_floating_point() else v.dtype)
            for k, v in state.items()
        }
    model.load_state_dict(state, strict=True, assign=True)
    model.reset_buffers()
    return model.eval(), raw


def merge_lora(state: dict[str, torch.Tensor], path: Path) -> None:
    """W += (alpha / rank) * B @ A for every adapted weight, in fp32, written back in W's dtype."""
    cfile = path / ADAPTER_CONFIG
    try:
        acfg = json.loads(cfile.read_text())
        scale = float(acfg["alpha"]) / float(acfg["rank"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError, ZeroDivisionError):
        raise CheckpointError(f"{cfile}: missing or invalid (needs 'rank' and 'alpha')") from None
    with safe_open(str(path / ADAPTER_WEIGHTS), framework="pt", device="cpu") as f:
        keys = set(f.keys())
        for key in sorted(k for k in keys if k.endswith(".lora_A")):
            target = key[: -len(".lora_A")]
            bkey = target + ".lora_B"
            if target not in state or bkey not in keys:
                raise CheckpointError(f"{path / ADAPTER_WEIGHTS}: adapter {key!r} has no matching weight or lora_B")
            A, B = f.get_tensor(key).float(), f.get_tensor(bkey).float()
            W = state[target]
            if B.shape[0] != W.shape[0] or A.shape[1] != W.shape[1] or A.shape[0] != B.shape[1]:
                raise CheckpointError(f"{path / ADAPTER_WEIGHTS}: adapter for {target!r} does not fit {tuple(W.shape)}")
            state[target] = (W.float() + scale * (B @ A)).to(W.dtype)
