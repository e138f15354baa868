"""Freed memory kept for reuse: the C allocator tuned for the pipeline's large temporaries.

glibc's ``malloc`` serves each request above a threshold (128 KiB, rising as it sees such
blocks freed, to at most 32 MiB) with a fresh ``mmap`` and hands it back to the kernel when it is
freed, and trims the top of its heap likewise. The network's layers and the descriptors make and
drop arrays of tens to hundreds of MiB for every batch of tiles, so each is faulted in again, a
page at a time: ``predict_cloud`` on the 10 M-point benchmark scene took 3.3 M page faults,
11 s of system time of a 37 s run. With the threshold at :data:`MMAP_THRESHOLD` and the heap's
top kept (:data:`TRIM_THRESHOLD`), freed blocks are reused: 0.16 M faults, the network stage
about a third faster, the peak about 0.2 GB higher (``docs/performance.md``).

:func:`reuse_freed_memory` does it while a whole-scan detection or a calibration runs, and
hands the kept memory back after. Training on four real scans was not clearly faster with it
(203.8 against 187.8 s, one pair, the same weights; 0.26 against 7.1 M page faults), so it
trains without. Detection block by block under a memory limit runs without it: blocks freed
in the middle of a heap that keeps them leave holes that the next block's arrays do not fit,
and the peak grew past the limit (1.09 GiB under ``--memory-limit 1GB``, 0.90 GiB without).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import os
import threading
from collections.abc import Iterator

__all__ = ["reuse_freed_memory"]

#: Requests up to this many bytes come from the heap, not a fresh mapping of their own.
MMAP_THRESHOLD = 1 << 30
#: Free memory at the heap's top kept up to this many bytes (glibc's limit, an int).
TRIM_THRESHOLD = (1 << 31) - 1
#: What the two are set back to afterwards: where glibc's own rising thresholds end (its
#: largest mmap threshold, 32 MiB on 64-bit, and twice that kept at the top). Once set they
#: no longer rise by themselves, so they are set where they would have risen to.
AFTER_MMAP_THRESHOLD = 32 << 20
AFTER_TRIM_THRESHOLD = 64 << 20

# mallopt's parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_lock = threading.Lock()
_depth = 0
_tuned = False


@functools.cache
def _glibc():
    """The C library where it is glibc, else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        libc.gnu_get_libc_version  # noqa: B018 - glibc's alone
        libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, Windows, musl)
        return None
    return libc


def _set(libc, mmap_threshold: int, trim_threshold: int) -> bool:
    # Both or neither: a trim threshold alone fixes the mmap threshold at its 128 KiB start.
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(
        libc.mallopt(_M_TRIM_THRESHOLD, trim_threshold)
    )


@contextlib.contextmanager
def reuse_freed_memory() -> Iterator[bool]:
    """Keep freed memory for reuse within the block (module docstring); yields True where
    the allocator was tuned (glibc), False where there is none such (nothing changes).
    Blocks may nest and run in several threads: the tuning holds until the last one ends,
    which hands the free memory back (``malloc_trim``) and sets :data:`AFTER_MMAP_THRESHOLD`
    and :data:`AFTER_TRIM_THRESHOLD`. Where the user tuned the allocator already (a
    ``MALLOC_*_`` variable or glibc's malloc tunables in the environment) nothing changes.
    Results do not depend on it; only time and page faults do."""
    global _depth, _tuned
    libc = None if _user_tuned() else _glibc()
    if libc is None:
        yield False
        return
    with _lock:
        if _depth == 0:
            _tuned = _set(libc, MMAP_THRESHOLD, TRIM_THRESHOLD)
        _depth += 1
        tuned = _tuned
    try:
        yield tuned
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _tuned:
                _set(libc, AFTER_MMAP_THRESHOLD, AFTER_TRIM_THRESHOLD)
                libc.malloc_trim(0)
                _tuned = False


def _user_tuned() -> bool:
    """Whether the environment sets glibc's malloc parameters."""
    env = os.environ
    return any(k.startswith("MALLOC_") and k.endswith("_") for k in env) or (
        "glibc.malloc" in env.get("GLIBC_TUNABLES", "")
    )
