"""The C heap's policy for tensor work (glibc's malloc; a no-op with any other C library).

glibc serves every allocation above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and
unmaps it on ``free``, so a buffer that a training step allocates and frees again and again
comes back as new zeroed pages each time; the kernel's page faults and zeroing count as system
time. Measured on the 2-core AMD EPYC with the compiled Ours-L step (one rank of the campaign:
batch 32, N = 700, fp32, beside the campaign's two ranks): 130,000–300,000 page faults and
0.9–1.8 s of system time per step of 6–8 s of user time with glibc's defaults; with
:func:`keep_freed_memory`, no faults and 0.01–0.03 s, for 9 % more peak memory (2.55 → 2.79 GB).
In an interleaved A/B in one process (``benchmarks/train_heap_ab.py``) on the idle machine, the
median step took 7.68 → 6.23 s of wall time (1.23x), system time 1.40 → 0.09 s, user time equal;
for Ours (N = 448, batch 32) 5.73 → 4.52 s (1.27x). Inference gains too (the CLI sets the policy
before MambaH-Fit runs; ``benchmarks/infer_heap_ab.py``): Ours-L on 2,000 queries with 2 threads,
60.2 → 49.8 s (1.21x).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
from typing import Optional

# mallopt(3) parameter numbers (glibc's malloc.h), and glibc's defaults for them.
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_DEFAULT_TRIM_THRESHOLD = 128 * 1024
_DEFAULT_MMAP_MAX = 65536
# Settings a user may have chosen themselves, which keep_freed_memory then leaves alone.
_USER_SETTINGS = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_")


def _glibc() -> Optional[ctypes.CDLL]:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt, libc.malloc_trim                  # noqa: B018 (glibc has both)
    except (OSError, AttributeError):
        return None
    return libc


def release_free_memory() -> None:
    """Hand the C heap's free pages back to the OS (glibc's ``malloc_trim``).

    Sampling and indexing hundreds of clouds leaves their temporaries as free holes in the heap,
    which glibc keeps: measured on 24 clouds of 100k points, 12.7 MB per cloud before, 9.5 after.
    Training calls it once its data is loaded, before the data-parallel ranks fork and share it.
    """
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


def keep_freed_memory() -> bool:
    """From now on, serve large allocations from the heap and keep freed memory for reuse
    (``mallopt``: no mmap, no trimming), so that repeated steps reuse the same pages. Returns
    whether the policy was set: not without glibc, and not when the environment already sets
    ``MALLOC_MMAP_MAX_``, ``MALLOC_TRIM_THRESHOLD_``, ``MALLOC_MMAP_THRESHOLD_`` or a
    ``glibc.malloc`` tunable (the user's choice stands).

    The process then keeps its peak heap until it exits (:func:`release_free_memory` still
    trims on request), which suits a training run: its steps need that peak again and again.
    Forked children inherit the policy.
    """
    if any(k in os.environ for k in _USER_SETTINGS) \
            or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    libc = _glibc()
    if libc is None:
        return False
    return bool(libc.mallopt(_M_MMAP_MAX, 0)) and \
        bool(libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2 ** 31 - 1)))


def restore_default_heap() -> bool:
    """Undo :func:`keep_freed_memory`: glibc's default mmap and trim settings, then a trim (as a
    fresh process would start). For A/B measurements (``benchmarks/train_heap_ab.py``). Returns
    whether it applied (glibc only)."""
    libc = _glibc()
    if libc is None:
        return False
    ok = bool(libc.mallopt(_M_MMAP_MAX, _DEFAULT_MMAP_MAX)) and \
        bool(libc.mallopt(_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD))
    libc.malloc_trim(0)
    return ok
