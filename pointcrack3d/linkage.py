"""Single linkage and geodesic growth of points, exactly, in a grid of cells.

The radius rule is **inclusive**: two points exactly ``radius`` apart are neighbours
(``dx² + dy² + dz² <= radius²`` in float64). The partition is the connected components of that
graph, which is single linkage cut at ``radius`` and ``DBSCAN(eps=radius, min_samples=1)``.

Single linkage hashes points into a grid of cubic cells whose diagonal is just under
``radius``, so that a cell's points are all neighbours, and neighbours lie at most two cells
apart along each axis. Points are sorted by cell key; a numba kernel joins each cell's points
in a union-find forest, then each cell to its 62 "forward" cells, nearest first, at the first
pair of points within ``radius`` (a pair of cells already joined is not looked at). A cloud
that spans more than 2**26 such cells along an axis, where the floor of a cell index could err
by more than the cells' slack, is put in cells a hair larger than ``radius``, each pair of
points in a cell looked at. Memory is O(N): a few arrays of N integers and one sorted copy of
the coordinates, never a list of pairs.

Geodesic growth (:func:`grow_clusters`) runs a multi-source Dijkstra search over cells a hair
larger than ``radius`` (each point's neighbours in its own or the 26 cells around), on the
graph's components that hold seeds of more than one label, in groups of components at once.
"""

from __future__ import annotations

import itertools
import os
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

from pointcrack3d.errors import BadInputError

__all__ = ["euclidean_clusters", "grow_clusters"]

# Cells slightly larger than the radius, so rounding in (x - min) / cell never puts two points
# that are within the radius more than one cell apart.
_CELL_SLACK = 1.0 + 1e-9
# Single linkage's cells are this much smaller than the radius (times _CELL_SLACK): their
# diagonal stays under the radius, so the points of a cell are neighbours without a look.
_FINE = np.sqrt(3.0) * (1.0 + 1e-6)
# ... while the cloud spans fewer such cells along each axis than this (the floor of a cell
# index below 2**26 errs by far less than the 1e-6 of slack); beyond, cells of the radius.
_FINE_CELLS = 2.0**26


@numba.njit(cache=True, inline="always")
def _find(parent: np.ndarray, i: int) -> int:
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:  # path compression
        nxt = parent[i]
        parent[i] = root
        i = nxt
    return root


@numba.njit(cache=True, inline="always")
def _within(xyz: np.ndarray, i: int, j: int, r2: float) -> bool:
    dx = xyz[j, 0] - xyz[i, 0]
    dy = xyz[j, 1] - xyz[i, 1]
    dz = xyz[j, 2] - xyz[i, 2]
    return dx * dx + dy * dy + dz * dz <= r2


@numba.njit(cache=True, nogil=True)
def _join_cells(
    xyz: np.ndarray,
    cell_keys: np.ndarray,
    cell_start: np.ndarray,
    offsets: np.ndarray,
    r2: float,
    parent: np.ndarray,
    whole: bool,
) -> None:
    """Join the pairs of points within ``sqrt(r2)``; points sorted by cell, (M, 3),
    ``offsets``: the forward cells that can hold a neighbour, nearest first. ``whole``: the
    cells' diagonal is under the radius, so a cell's points are joined without a look, two
    cells at their first pair within the radius, and a pair of cells already joined is not
    looked at; else every pair in a cell and in two cells is looked at."""
    n_cells = cell_keys.shape[0]
    for c in range(n_cells):
        a0, a1 = cell_start[c], cell_start[c + 1]
        for i in range(a0 + 1, a1):
            if whole:
                parent[i] = a0
                continue
            for j in range(a0, i):
                if _within(xyz, i, j, r2):
                    _union(parent, j, i)
    for c in range(n_cells):
        a0, a1 = cell_start[c], cell_start[c + 1]
        for k in range(offsets.shape[0]):
            target = cell_keys[c] + offsets[k]
            nb = np.searchsorted(cell_keys, target)
            if nb >= n_cells or cell_keys[nb] != target:
                continue
            b0, b1 = cell_start[nb], cell_start[nb + 1]
            if whole and _find(parent, a0) == _find(parent, b0):
                continue
            linked = False
            for i in range(a0, a1):
                for j in range(b0, b1):
                    if _within(xyz, i, j, r2):
                        if not whole:
                            _union(parent, i, j)
                            continue
                        linked = True
                        break
                if linked:
                    break
            if linked:
                _union(parent, a0, b0)


@numba.njit(cache=True, inline="always")
def _union(parent: np.ndarray, i: int, j: int) -> None:
    """Join the sets of i and j; the smaller root index becomes the root."""
    ri = _find(parent, i)
    rj = _find(parent, j)
    if ri < rj:
        parent[rj] = ri
    elif rj < ri:
        parent[ri] = rj


@numba.njit(cache=True)
def _roots(parent: np.ndarray) -> None:
    for i in range(parent.shape[0]):
        parent[i] = _find(parent, i)


@numba.njit(cache=True, nogil=True)
def _grow_cells(
    xyz: np.ndarray,
    cell_keys: np.ndarray,
    cell_start: np.ndarray,
    offsets: np.ndarray,
    r2: float,
    label: np.ndarray,
    reach: np.ndarray,
    slot: np.ndarray,
) -> None:
    """Multi-source Dijkstra over the "distance <= sqrt(r2)" graph, in place on ``label``.

    Points sorted by cell, (M, 3), and within a cell the points to be reached first:
    ``cell_start[c] + reach[c]`` ends them; ``label >= 0`` marks seeds, -1 the points to be
    reached; ``slot``: -1 per point, in integers wide enough for M (the queue's bookkeeping).
    Each reached point takes the label of its nearest seed by path length (ties: smaller
    label). Seeds keep their labels and paths may pass through them.
    """
    m = xyz.shape[0]
    n_cells = cell_keys.shape[0]
    n_off = offsets.shape[0]
    cell_of = np.empty(m, dtype=np.int32)
    for c in range(n_cells):
        for i in range(cell_start[c], cell_start[c + 1]):
            cell_of[i] = c
    # Each cell's neighbour cells, looked up once rather than at every point taken off the heap.
    neighbours = np.empty((n_cells, n_off), dtype=np.int32)
    for c in range(n_cells):
        for k in range(n_off):
            target = cell_keys[c] + offsets[k]
            nb = np.searchsorted(cell_keys, target)
            neighbours[c, k] = nb if nb < n_cells and cell_keys[nb] == target else -1
    # The queue: a binary heap of points keyed by (dist, label) with decrease-key; slot holds a
    # point's place in it, -1 never queued, -2 settled. Seeds (all at 0) are settled first.
    # left: each cell's points to be reached not settled yet (a cell with none is not looked at).
    left = reach.copy()
    dist = np.full(m, np.inf)
    heap = np.empty(m, dtype=slot.dtype)
    size = 0
    for i in range(m):
        if label[i] >= 0:
            dist[i] = 0.0
            slot[i] = -2
    u = 0
    while True:
        if u < m:  # the seeds, in order
            i = u
            u += 1
            if slot[i] != -2:  # not a seed (it may hold a label, not yet its own)
                continue
        elif size > 0:
            i = heap[0]
            slot[i] = -2
            left[cell_of[i]] -= 1
            size -= 1
            if size > 0:
                _sift_down(heap, slot, dist, label, heap[size], size)
        else:
            break
        d, lab = dist[i], label[i]
        xi, yi, zi = xyz[i, 0], xyz[i, 1], xyz[i, 2]
        for k in range(n_off):
            nb = neighbours[cell_of[i], k]
            if nb < 0 or left[nb] == 0:
                continue
            for j in range(cell_start[nb], cell_start[nb] + reach[nb]):
                dx = xyz[j, 0] - xi
                dy = xyz[j, 1] - yi
                dz = xyz[j, 2] - zi
                d2 = dx * dx + dy * dy + dz * dz
                if d2 > r2 or slot[j] == -2:
                    continue
                nd = d + np.sqrt(d2)
                if nd < dist[j] or (nd == dist[j] and lab < label[j]):
                    dist[j] = nd
                    label[j] = lab
                    at = slot[j]
                    if at == -1:
                        at = size
                        size += 1
                    _sift_up(heap, slot, dist, label, j, at)


@numba.njit(cache=True, inline="always")
def _before(dist: np.ndarray, label: np.ndarray, a: int, b: int) -> bool:
    return dist[a] < dist[b] or (dist[a] == dist[b] and label[a] < label[b])


@numba.njit(cache=True)
def _sift_up(heap, slot, dist, label, j: int, at: int) -> None:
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
def _sift_down(heap, slot, dist, label, x: int, size: int) -> None:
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


def _check_xyz(xyz: np.ndarray, name: str = "xyz") -> np.ndarray:
    """``xyz`` as contiguous float64 (M, 3) coordinates, all finite (``name``: for messages)."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise BadInputError(None, f"{name} must have shape (M, 3), got {xyz.shape}")
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz)).any(axis=1).sum())
        raise BadInputError(None, f"{name} holds {bad} point(s) with NaN or infinite coordinates")
    return xyz


def _grid(xyz: np.ndarray, radius: float, within: np.ndarray | None = None):
    """Points sorted into cubic cells a hair larger than ``radius`` (and inside a cell by
    ``within`` when given, stably).

    Returns ``(order, sorted_xyz, cell_keys, cell_start, dims)``: ``sorted_xyz = xyz[order]``,
    the sorted distinct cell keys, the start of each cell's run in ``sorted_xyz`` (plus the end),
    and the grid's dimensions (with a padding ring, so neighbour keys never wrap).
    """
    m = xyz.shape[0]
    lo = xyz.min(axis=0)
    cell = radius * _CELL_SLACK
    ijk = np.floor((xyz - lo) / cell).astype(np.int64) + 1  # +1: a padding ring of cells
    dims = ijk.max(axis=0) + 2
    if float(dims[0]) * float(dims[1]) * float(dims[2]) > 2.0**62:
        raise BadInputError(
            None,
            f"radius {radius!r} is too small for the extent {np.ptp(xyz, axis=0)} of the points "
            "(more than 2**62 grid cells); use a larger radius or split the cloud",
        )
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    del ijk
    order = np.argsort(keys, kind="stable") if within is None else np.lexsort((within, keys))
    keys = keys[order]
    sorted_xyz = xyz[order]
    first = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    cell_keys = keys[first]
    cell_start = np.append(first, m).astype(np.int64)
    return order, sorted_xyz, cell_keys, cell_start, dims


def _offsets(dims: np.ndarray) -> np.ndarray:
    """Key offsets of the 27 cells around a cell (itself included)."""
    return _keys_of(itertools.product((-1, 0, 1), repeat=3), dims)


def _forward_offsets(dims: np.ndarray, reach: int) -> np.ndarray:
    """Key offsets of the cells up to ``reach`` cells away along each axis that come after a
    cell (62 for reach 2, 13 for reach 1), nearest first."""
    steps = sorted(
        (d for d in itertools.product(range(-reach, reach + 1), repeat=3) if d > (0, 0, 0)),
        key=lambda d: (sum(a * a for a in d), d),
    )
    return _keys_of(steps, dims)


def _keys_of(steps, dims: np.ndarray) -> np.ndarray:
    """The key offsets of cell steps (dx, dy, dz) on a grid of ``dims`` cells, in their order."""
    return np.array([(dx * dims[1] + dy) * dims[2] + dz for dx, dy, dz in steps], dtype=np.int64)


def _per_point(xyz: np.ndarray, values, name: str) -> np.ndarray:
    """``values`` as an array, checked to hold one value per point of ``xyz``."""
    values = np.asarray(values)
    if values.shape != (xyz.shape[0],):
        raise BadInputError(
            None, f"{name} must have shape ({xyz.shape[0]},) to match xyz, got {values.shape}"
        )
    return values


def _check_radius(radius: float) -> float:
    radius = float(radius)
    if not np.isfinite(radius) or radius <= 0:
        raise BadInputError(None, f"radius must be a finite number > 0, got {radius!r}")
    return radius


def euclidean_clusters(xyz: np.ndarray, radius: float) -> np.ndarray:
    """Connected components of the graph "distance <= radius" (inclusive), exactly.

    Same partition as single linkage cut at ``radius`` or ``DBSCAN(eps=radius, min_samples=1)``.
    Labels are numbered by each cluster's first point in input order (point 0 is in cluster 0).

    Args:
        xyz: Coordinates, (M, 3), float64 (survey coordinates are fine).
        radius: Linking distance in metres, > 0.

    Returns:
        Labels 0..K-1, (M,) int64.
    """
    return _components(_check_xyz(xyz), _check_radius(radius))


def _components(xyz: np.ndarray, radius: float) -> np.ndarray:
    """:func:`euclidean_clusters` of checked coordinates and radius."""
    m = xyz.shape[0]
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    # Cells under the radius's diagonal while their indices are small enough for the floor of
    # (x - min) / cell to be exact to far below the slack; else cells a hair larger than the
    # radius, each pair in a cell looked at.
    span = np.ptp(xyz, axis=0) / (radius / _FINE) + 4.0  # cells along each axis, padded
    fine = float(span.max()) < _FINE_CELLS and float(np.prod(span)) < 2.0**61
    order, sorted_xyz, cell_keys, cell_start, dims = _grid(xyz, radius / _FINE if fine else radius)
    parent = np.arange(m, dtype=np.int64)
    offsets = _forward_offsets(dims, 2 if fine else 1)
    _join_cells(sorted_xyz, cell_keys, cell_start, offsets, radius * radius, parent, fine)
    _roots(parent)
    del sorted_xyz

    roots = np.empty(m, dtype=np.int64)
    roots[order] = order[parent]  # root of each point, as an input index
    del parent, order
    # Number clusters by their first point in input order.
    uniq, first_idx, inverse = np.unique(roots, return_index=True, return_inverse=True)
    rank = np.empty(uniq.size, dtype=np.int64)
    rank[np.argsort(first_idx, kind="stable")] = np.arange(uniq.size)
    return rank[inverse.ravel()]


def grow_clusters(
    xyz: np.ndarray, labels: np.ndarray, radius: float, threads: int | None = None
) -> np.ndarray:
    """Grow labelled seed points into unlabelled ones along chains of short steps, exactly.

    Every unlabelled point (-1) that a chain of points with steps of at most ``radius``
    (inclusive) links to a seed takes the label of the seed nearest to it along such chains
    (shortest path length; equal lengths go to the smaller label); points no chain reaches stay
    -1. Seeds keep their labels, and chains may pass through seeds of any label. Lengths are
    sums of floats along the chain (Dijkstra's): where two chains' lengths differ by a last-bit
    rounding only (points on a lattice, as integer-scaled LAS coordinates are), either seed
    may win.

    Args:
        xyz: Coordinates, (M, 3).
        labels: Seed label per point, (M,) integers: >= 0 seed, -1 to be assigned.
        radius: Longest step in metres, > 0.
        threads: Groups of the graph's components grown at once; None = one per core. The
            labels do not depend on it.

    Returns:
        Labels, (M,) int64: the seeds' own, the grown ones, and -1 where none reached.
    """
    xyz = _check_xyz(xyz)
    radius = _check_radius(radius)
    labels = _per_point(xyz, labels, "labels")
    labels = labels.astype(np.int64)
    if (labels < -1).any():
        raise BadInputError(None, "labels must be >= 0 for seeds and -1 for points to assign")
    if xyz.shape[0] == 0 or not (labels >= 0).any() or (labels >= 0).all():
        return labels
    # The graph's components with seeds of one label take it whole (every point of one is
    # reached); those with seeds of several are grown, in groups of about equal size, at once.
    comp = _components(xyz, radius)
    seeded = labels >= 0
    low = np.full(int(comp.max()) + 1, np.iinfo(np.int64).max)
    high = np.full(low.size, -1)
    np.minimum.at(low, comp[seeded], labels[seeded])
    np.maximum.at(high, comp[seeded], labels[seeded])
    out = np.where(high[comp] >= 0, low[comp], -1)
    out[seeded] = labels[seeded]
    groups = _groups(comp, np.flatnonzero(low < high), _cores() if threads is None else threads)

    def grow(at: np.ndarray) -> np.ndarray:
        return _grow(xyz[at], labels[at], radius)

    if len(groups) == 1:
        out[groups[0]] = grow(groups[0])
    elif groups:
        with ThreadPoolExecutor(len(groups)) as pool:
            for at, grown in zip(groups, pool.map(grow, groups), strict=True):
                out[at] = grown
    return out


def _groups(comp: np.ndarray, chosen: np.ndarray, n: int) -> list[np.ndarray]:
    """The points of the ``chosen`` components (``comp``: each point's) in up to ``n`` groups
    of about equal size: each component, largest first, to the group with fewest points."""
    if not chosen.size:
        return []
    sizes = np.bincount(comp)
    group = np.full(sizes.size, -1)
    load = np.zeros(max(1, n), dtype=np.int64)
    for c in chosen[np.argsort(-sizes[chosen], kind="stable")]:
        g = int(np.argmin(load))
        group[c] = g
        load[g] += sizes[c]
    of_point = group[comp]
    return [np.flatnonzero(of_point == g) for g in range(load.size) if load[g]]


def _grow(xyz: np.ndarray, labels: np.ndarray, radius: float) -> np.ndarray:
    """:func:`grow_clusters` of checked arguments by one multi-source Dijkstra search."""
    # Within each cell the points to be reached come first: only they are looked at as
    # neighbours (seeds are never reached).
    order, sorted_xyz, cell_keys, cell_start, dims = _grid(xyz, radius, labels >= 0)
    sorted_labels = labels[order]
    cell = np.repeat(np.arange(cell_keys.size, dtype=np.int32), np.diff(cell_start))
    reach = np.bincount(cell[sorted_labels < 0], minlength=cell_keys.size)
    del cell
    _grow_cells(
        sorted_xyz,
        cell_keys,
        cell_start,
        _offsets(dims),
        radius**2,
        sorted_labels,
        reach,
        np.full(len(order), -1, dtype=np.int32 if len(order) < 2**31 else np.int64),
    )
    out = np.empty_like(labels)
    out[order] = sorted_labels
    return out


def _cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform
        return os.cpu_count() or 1


def _lex_first(pts: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Per cluster 0..n-1, the rank of its lexicographically smallest (x, y, z) point (equal
    points: the first) among the clusters' smallest points; n for a cluster with no point."""
    first = _smallest_points(pts, labels, n)
    rank = np.full(n, n, dtype=np.int64)
    some = np.flatnonzero(first >= 0)
    at = first[some]
    rank[some[np.lexsort((at, pts[at, 2], pts[at, 1], pts[at, 0]))]] = np.arange(some.size)
    return rank


@numba.njit(cache=True, nogil=True)
def _smallest_points(pts: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Per label 0..n-1, the index of its lexicographically smallest (x, y, z) point, the first
    of equal ones; -1 for a label with none."""
    first = np.full(n, -1, dtype=np.int64)
    for i in range(pts.shape[0]):
        c = labels[i]
        b = first[c]
        if b < 0:
            first[c] = i
            continue
        for a in range(3):
            if pts[i, a] != pts[b, a]:
                if pts[i, a] < pts[b, a]:
                    first[c] = i
                break
    return first


def _grow_ranked(
    pts: np.ndarray, seed_at: np.ndarray, seed_labels: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`grow_clusters` over ``pts`` from the seeds at ``seed_at`` with labels 0..C-1,
    renumbered by each label's lexicographically smallest seed point, so that equal-length
    ties do not depend on the order of the points. Returns the grown labels (-1 where no
    chain reaches) and the renumbering (C,)."""
    first = _lex_first(pts[seed_at], seed_labels, int(seed_labels.max()) + 1)
    rank = np.empty_like(first)
    rank[np.argsort(first)] = np.arange(first.size)
    grown = np.full(pts.shape[0], -1, dtype=np.int64)
    grown[seed_at] = rank[seed_labels]
    return grow_clusters(pts, grown, radius), rank


def _ids_by_size(pts: np.ndarray, labels: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Crack id per point of clusters ``labels`` 0..K-1, 0 where ``keep`` (K,) is false: ids
    1.. by size, largest first, ties to the cluster with the lexicographically smaller
    smallest point, so that they do not depend on the order of the points."""
    sizes = np.bincount(labels, minlength=keep.size)
    first_pos = _lex_first(pts, labels, sizes.size)  # tie-break key
    kept = np.flatnonzero(keep)
    kept = kept[np.lexsort((first_pos[kept], -sizes[kept]))]
    new_id = np.zeros(sizes.size, dtype=np.int32)
    new_id[kept] = np.arange(1, kept.size + 1, dtype=np.int32)
    return new_id[labels]
