import numpy as np

from model_core.runtime import release_memory, tune_allocator


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def test_release_memory_hands_a_freed_peak_back():
    """With the allocator tuned to keep freed memory (fast repeated batches), a freed 256 MiB peak
    stays in the process until release_memory trims the heap."""
    if not tune_allocator():
        return  # not glibc: nothing to tune or trim
    chunks = [np.ones(1 << 20) for _ in range(32)]  # 32 x 8 MiB, touched, inside the heap
    del chunks
    held = _rss_mib()
    assert release_memory()
    assert _rss_mib() < held - 128
