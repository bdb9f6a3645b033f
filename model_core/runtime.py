"""Process-level settings for fast CPU inference."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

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
