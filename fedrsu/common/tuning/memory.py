"""The process's heap policy for training: keep freed memory while training, hand it back after.

A training step on point clouds allocates large temporaries (a FlowStep3D ``paper`` step at
4096 points makes dozens of 33 MiB neighbourhood tensors). glibc serves every allocation above
its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and unmaps it on free, so each such
tensor pays ~8,000 page faults and the kernel's zeroing of its pages, step after step: on this
project's 2-core machine a 33 MiB ``square().sum(0)`` took 10.2 ms that way and 4.1 ms from
reused heap, and a whole FlowStep3D step ran ~9 % faster (``bench/backbones.py``).

:func:`reuse_freed_memory` makes glibc keep freed memory in the heap for reuse (no mmap, no
automatic trimming); :func:`release_memory` returns the free heap to the OS in one go when it
holds more than ``KEEP_BETWEEN_CALLS`` (the client actors call it after each call's work: an
idle actor of a large model holds only its live state, while a small model's next round
reuses its pages instead of faulting them in again).
Both are no-ops where glibc's ``mallopt`` / ``malloc_trim`` are not available.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import threading
from typing import Any

M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
KEEP_FREE_BYTES = 2**31 - 1  # glibc trims the heap's top only beyond this much free memory
KEEP_BETWEEN_CALLS = 64 * 2**20  # free heap an idle process may keep for its next call


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


_LIBC: dict[str, Any] = {}


def _libc_function(name: str):
    if name not in _LIBC:
        path = ctypes.util.find_library("c")
        _LIBC[name] = getattr(ctypes.CDLL(path), name, None) if path else None
    return _LIBC[name]


def reuse_freed_memory() -> bool:
    """Serve large allocations from the heap and never trim it automatically (process-wide).
    Returns False where this libc has no ``mallopt``."""
    mallopt = _libc_function("mallopt")
    if mallopt is None:
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(mallopt(M_MMAP_MAX, 0)) and bool(mallopt(M_TRIM_THRESHOLD, KEEP_FREE_BYTES))


def free_heap_bytes() -> int | None:
    """Free bytes held in glibc's heap (``mallinfo2().fordblks``); None without ``mallinfo2``."""
    info = _libc_function("mallinfo2")
    if info is None:
        return None
    info.restype = _MallInfo2
    return int(info().fordblks)


def release_memory(keep_bytes: int = 0) -> bool:
    """Hand the heap's free memory back to the OS (glibc keeps it otherwise), unless it holds
    at most ``keep_bytes``. Returns whether it trimmed."""
    trim = _libc_function("malloc_trim")
    if trim is None:
        return False
    free = free_heap_bytes()
    if keep_bytes and free is not None and free <= keep_bytes:
        return False
    trim(0)
    return True


def release_memory_soon() -> None:
    """:func:`release_memory` on a short-lived thread, so that the call that freed the memory
    returns (and its result travels) at once; ctypes drops the GIL while glibc trims."""
    threading.Thread(target=release_memory, args=(KEEP_BETWEEN_CALLS,), name="malloc-trim", daemon=True).start()
