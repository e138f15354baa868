"""A binary heap of node indices with decrease-key, for the Dijkstra searches in numba.

``heap[:size]`` holds nodes; ``slot[node]`` is a node's place in it (the caller keeps -1 for
never queued and -2 for settled). Nodes are ordered by ``dist``, then by ``label`` (pass
zeros where only the distance counts).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _before(dist: np.ndarray, label: np.ndarray, a: int, b: int) -> bool:
    return dist[a] < dist[b] or (dist[a] == dist[b] and label[a] < label[b])


@numba.njit(cache=True)
def sift_up(heap, slot, dist, label, j: int, at: int) -> None:
    """Put point ``j`` at heap place ``at`` (its own, or the new last) and sift it up."""
    while at > 0:
        up = (at - 1) // 2
        if not _before(dist, label, j, heap[up]):
            break
        heap[at] = heap[up]
        slot[heap[at]] = at
        at = up
    heap[at] = j
    slot[j] = at


@numba.njit(cache=True)
def sift_down(heap, slot, dist, label, x: int, size: int) -> None:
    """Put point ``x`` at the top of a heap of ``size`` and sift it down."""
    at = 0
    while 2 * at + 1 < size:
        c = 2 * at + 1
        if c + 1 < size and _before(dist, label, heap[c + 1], heap[c]):
            c += 1
        if not _before(dist, label, heap[c], x):
            break
        heap[at] = heap[c]
        slot[heap[at]] = at
        at = c
    heap[at] = x
    slot[x] = at
