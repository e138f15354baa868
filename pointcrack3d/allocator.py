"""Freed memory kept for reuse: the C allocator tuned for the pipeline's large temporaries.

glibc's ``malloc`` serves each request above a threshold (128 KiB, rising as it sees such
blocks freed, to at most 32 MiB) with a fresh ``mmap`` and hands it back to the kernel when it is
freed, and trims the top of its heap likewise. The network's layers and the descriptors make and
drop arrays of tens to hundreds of MiB for every batch of tiles, so each is faulted in again, a
page at a time: detecting the 10 M-point benchmark scene took 3.3 M page faults, 11 s of system
time of a 37 s run. With the threshold at :data:`MMAP_THRESHOLD` and the heap's top kept
(:data:`TRIM_THRESHOLD`), freed blocks are reused: 0.16 M faults, the same peak memory
(``docs/performance.md``).

:func:`reuse_freed_memory` does it for the whole process, once. The command line does it for
every command; a program that calls the verbs can call it first. The memory a process has
held is then kept until it exits, so its resident size stays at its peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["reuse_freed_memory"]

#: Requests up to this many bytes come from the heap, not a fresh mapping of their own.
MMAP_THRESHOLD = 1 << 30
#: Free memory at the heap's top kept up to this many bytes (glibc's limit, an int).
TRIM_THRESHOLD = (1 << 31) - 1

# mallopt's parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


@functools.cache
def reuse_freed_memory() -> bool:
    """Tune the C allocator to keep freed memory for reuse (module docstring). Returns True
    where it was tuned (glibc), False where there is no such allocator (nothing changes).
    Results do not depend on it; only time and page faults do."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt, version = libc.mallopt, libc.gnu_get_libc_version
    except (OSError, AttributeError, TypeError):  # not glibc (macOS, Windows, musl)
        return False
    del version
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # Both or neither: a trim threshold alone fixes the mmap threshold at its 128 KiB start.
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
