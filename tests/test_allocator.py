"""The allocator tuning: freed large blocks are kept for reuse within the block, handed back
after."""

import os
import platform
import resource

import numpy as np
import pytest

from pointcrack3d import allocator
from pointcrack3d.allocator import reuse_freed_memory

LINUX_GLIBC = platform.libc_ver()[0] == "glibc" and os.path.exists("/proc/self/statm")


def _resident_mib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") >> 20


def _held_after_free(size_mib: int) -> tuple[int, int]:
    """Resident MiB with an array of ``size_mib`` made and touched, and after it is freed."""
    a = np.ones(size_mib << 20, np.uint8)
    held = _resident_mib()
    del a
    return held, _resident_mib()


@pytest.mark.skipif(not LINUX_GLIBC, reason="the tuning is glibc's; resident size from /proc")
def test_freed_memory_is_kept_inside_nested_blocks_and_handed_back_after() -> None:
    with reuse_freed_memory() as tuned:
        assert tuned is True
        with reuse_freed_memory() as again:
            assert again is True
        held, after = _held_after_free(256)  # the inner block's end leaves it tuned
        assert after >= held - 16  # untuned, the block is unmapped: 256 MiB handed back
        b = np.ones(200 << 20, np.uint8)  # the next large array takes the kept memory
        assert _resident_mib() <= held + 16
        del b
    assert _resident_mib() <= held - 150  # handed back at the end
    held, after = _held_after_free(256)
    assert after <= held - 200  # and no longer kept
    # but blocks of a few MiB are reused as glibc's own risen thresholds would
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(50):
        np.ones(4 << 20, np.uint8)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before < 50 * 1024 // 4


def test_the_user_s_own_malloc_settings_are_left_alone(monkeypatch) -> None:
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "65536")
    with reuse_freed_memory() as tuned:
        assert tuned is False
    monkeypatch.delenv("MALLOC_MMAP_THRESHOLD_")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=1")
    with reuse_freed_memory() as tuned:
        assert tuned is False


def test_without_glibc_nothing_changes(monkeypatch) -> None:
    monkeypatch.setattr(allocator, "_glibc", lambda: None)
    with reuse_freed_memory() as tuned:
        assert tuned is False
    assert allocator._depth == 0
