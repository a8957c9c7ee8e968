"""Keep freed heap memory in the process for reuse, so per-update tensors do not cost fresh pages.

glibc serves each allocation above its mmap threshold (128 KiB at first, rising to at most 32 MiB) with fresh
pages from the kernel and hands them back on free, so an update's multi-MB activations page-fault on every
step. Pinning the threshold at its 32 MiB ceiling and trimming the heap only above 1 GiB keeps that memory
in malloc's free lists: bench/learner.py measured 1.07-1.13x the updates per CPU second for it (the PyTorch
CPU tuning guide's advice to swap in jemalloc/tcmalloc, without a new dependency). Arrays above 32 MiB,
such as the replay's frame store, are still mapped and returned as before.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc malloc.h
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 1 << 30


def keep_freed_memory() -> bool:
    """Set the two glibc malloc options; True if they took effect (False off glibc, e.g. macOS or musl)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
