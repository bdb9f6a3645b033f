"""The runtime: seeded generators, the compute dtype, and process-level settings for fast CPU
inference."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import hashlib
from pathlib import Path
from typing import Any

import torch

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3


@functools.cache
def tune_allocator() -> bool:
    """Keep freed memory in glibc's heap instead of returning it to the OS after every large
    tensor: without this each activation (tens of MB) is a fresh mmap whose pages fault in on
    first touch, which made elementwise ops 3-4x slower than the memory allows on these machines.
    Returns whether the settings were applied (False off glibc)."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(M_MMAP_THRESHOLD, 1 << 30) == 1
        ok &= libc.mallopt(M_TRIM_THRESHOLD, 1 << 31) == 1
        return bool(ok)
    except (OSError, AttributeError):
        return False


def release_memory() -> bool:
    """Hand the heap's free memory back to the OS (glibc ``malloc_trim``): ``tune_allocator`` keeps
    it for speed, so after one heavy batch the process would hold that batch's peak for good. Call it
    when the model is idle; the next batch faults its pages in again. Returns whether it ran."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        ctypes.CDLL(name).malloc_trim(0)
        return True
    except (OSError, AttributeError):
        return False


def derive_seed(seed: int, *keys: Any) -> int:
    digest = hashlib.blake2b(repr((int(seed),) + keys).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def generator(seed: int, *keys: Any) -> torch.Generator:
    return torch.Generator().manual_seed(derive_seed(seed, *keys))


def cpu_supports_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_dtype(dtype: str | torch.dtype, device: torch.device) -> torch.dtype:
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype == "auto":
        return torch.bfloat16 if device.type == "cuda" or cpu_supports_bf16() else torch.float32
    table = {"bf16": torch.bfloat16, "bfloat16": torch.bfloat16, "fp32": torch.float32, "float32": torch.float32}
    if dtype not in table:
        raise ValueError(f"dtype must be auto, bf16 or fp32, got {dtype!r}")
    return table[dtype]
