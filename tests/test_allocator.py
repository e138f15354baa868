"""The allocator tuning: freed large blocks are reused, not faulted in again."""

import os
import platform

import numpy as np
import pytest

from pointcrack3d.allocator import reuse_freed_memory

GLIBC = platform.libc_ver()[0] == "glibc"


def _resident_mib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") >> 20


@pytest.mark.skipif(not GLIBC or not os.path.exists("/proc/self/statm"), reason="glibc, Linux")
def test_a_freed_large_array_stays_with_the_process_for_the_next() -> None:
    assert reuse_freed_memory() is True
    assert reuse_freed_memory() is True  # once per process, then the kept answer
    a = np.ones(256 << 20, np.uint8)
    held = _resident_mib()
    del a
    assert _resident_mib() >= held - 16  # untuned: the block is unmapped, 256 MiB handed back
    b = np.ones(200 << 20, np.uint8)  # the next large array takes the kept memory
    assert _resident_mib() <= held + 16
    del b


def test_without_glibc_nothing_changes(monkeypatch) -> None:
    import ctypes

    def no_libc(name):
        raise OSError(f"{name}: no such library")

    reuse_freed_memory.cache_clear()
    monkeypatch.setattr(ctypes, "CDLL", no_libc)
    try:
        assert reuse_freed_memory() is False
    finally:
        reuse_freed_memory.cache_clear()
