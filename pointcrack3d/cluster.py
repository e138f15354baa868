"""Crack instances from per-point probabilities (paper §III-C, steps 2–4).

Points with ``prob >= threshold`` (Δ_H) are crack points; two crack points belong to one crack
when a chain of crack points links them with every step at most ``radius`` (Δ_r) long; cracks
with fewer than ``min_points`` (Δ_n) points are dropped.

The radius rule is **inclusive**: two points exactly ``radius`` apart are neighbours
(``dx² + dy² + dz² <= radius²`` in float64). The partition is the connected components of that
graph, which is single linkage cut at ``radius`` and ``DBSCAN(eps=radius, min_samples=1)``.

The fast path hashes points into a grid of cubic cells a hair larger than ``radius``; all
neighbours of a point then lie in its own or the 26 surrounding cells. Points are sorted by cell
key, and a numba kernel scans each cell against itself and its 13 "forward" neighbour cells,
joining pairs within ``radius`` in a union-find forest. Memory is O(N): a few arrays of N
integers and one sorted copy of the coordinates, never a list of pairs.
"""

from __future__ import annotations

import numba
import numpy as np

from pointcrack3d.errors import BadInputError

__all__ = ["cluster_cracks", "euclidean_clusters"]

# Cells slightly larger than the radius, so rounding in (x - min) / cell never puts two points
# that are within the radius more than one cell apart.
_CELL_SLACK = 1.0 + 1e-9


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


@numba.njit(cache=True)
def _union_cells(
    xyz: np.ndarray,
    cell_keys: np.ndarray,
    cell_start: np.ndarray,
    offsets: np.ndarray,
    r2: float,
    parent: np.ndarray,
) -> None:
    """Join every pair of points within ``sqrt(r2)``; points sorted by cell, (M, 3)."""
    n_cells = cell_keys.shape[0]
    for c in range(n_cells):
        a0 = cell_start[c]
        a1 = cell_start[c + 1]
        # Pairs inside the cell.
        for i in range(a0, a1):
            xi = xyz[i, 0]
            yi = xyz[i, 1]
            zi = xyz[i, 2]
            for j in range(i + 1, a1):
                dx = xyz[j, 0] - xi
                dy = xyz[j, 1] - yi
                dz = xyz[j, 2] - zi
                if dx * dx + dy * dy + dz * dz <= r2:
                    _union(parent, i, j)
        # Pairs with the 13 forward neighbour cells.
        for k in range(offsets.shape[0]):
            target = cell_keys[c] + offsets[k]
            nb = np.searchsorted(cell_keys, target)
            if nb >= n_cells or cell_keys[nb] != target:
                continue
            b0 = cell_start[nb]
            b1 = cell_start[nb + 1]
            for i in range(a0, a1):
                xi = xyz[i, 0]
                yi = xyz[i, 1]
                zi = xyz[i, 2]
                for j in range(b0, b1):
                    dx = xyz[j, 0] - xi
                    dy = xyz[j, 1] - yi
                    dz = xyz[j, 2] - zi
                    if dx * dx + dy * dy + dz * dz <= r2:
                        _union(parent, i, j)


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


def _check_xyz(xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise BadInputError(None, f"xyz must have shape (M, 3), got {xyz.shape}")
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz)).any(axis=1).sum())
        raise BadInputError(None, f"xyz holds {bad} point(s) with NaN or infinite coordinates")
    return xyz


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
    xyz = _check_xyz(xyz)
    radius = float(radius)
    if not np.isfinite(radius) or radius <= 0:
        raise BadInputError(None, f"radius must be a finite number > 0, got {radius!r}")
    m = xyz.shape[0]
    if m == 0:
        return np.zeros(0, dtype=np.int64)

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
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    sorted_xyz = xyz[order]
    first = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    cell_keys = keys[first]
    cell_start = np.append(first, m).astype(np.int64)
    del keys, first

    forward = [
        (dx, dy, dz)
        for dx in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dz in (-1, 0, 1)
        if (dx, dy, dz) > (0, 0, 0)
    ]
    offsets = np.array(
        [(dx * dims[1] + dy) * dims[2] + dz for dx, dy, dz in forward], dtype=np.int64
    )
    parent = np.arange(m, dtype=np.int64)
    _union_cells(sorted_xyz, cell_keys, cell_start, offsets, radius * radius, parent)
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


def cluster_cracks(
    xyz: np.ndarray,
    probs: np.ndarray,
    threshold: float = 0.59,
    radius: float = 0.04,
    min_points: int = 20,
    min_mean_prob: float = 0.0,
) -> np.ndarray:
    """Crack instance ids from per-point crack probabilities (paper §III-C).

    Points with ``probs >= threshold`` are clustered by :func:`euclidean_clusters`; clusters
    with fewer than ``min_points`` points, or whose points' mean probability is below
    ``min_mean_prob`` (Δ_p, not in the paper; 0 = off), become 0. Ids run 1..K by size,
    largest first; ties go to the cluster whose lexicographically smallest (x, y, z) point is
    smaller, so the ids do not depend on the order of the points.

    Args:
        xyz: Coordinates, (N, 3).
        probs: Crack probability per point, (N,); NaN is an error.
        threshold: Δ_H; a point is a crack point at or above it.
        radius: Δ_r in metres (inclusive).
        min_points: Δ_n, >= 1.
        min_mean_prob: Δ_p; a cluster is kept only if its mean probability reaches it.

    Returns:
        Crack ids, (N,) int32: 0 = no crack, 1..K = crack instance.
    """
    xyz = _check_xyz(xyz)
    probs = np.asarray(probs)
    if probs.shape != (xyz.shape[0],):
        raise BadInputError(
            None, f"probs must have shape ({xyz.shape[0]},) to match xyz, got {probs.shape}"
        )
    if np.isnan(probs).any():
        raise BadInputError(None, f"probs holds {int(np.isnan(probs).sum())} NaN value(s)")
    if not np.isfinite(threshold):
        raise BadInputError(None, f"threshold must be finite, got {threshold!r}")
    if int(min_points) != min_points or min_points < 1:
        raise BadInputError(None, f"min_points must be an integer >= 1, got {min_points!r}")
    if not np.isfinite(min_mean_prob):
        raise BadInputError(None, f"min_mean_prob must be finite, got {min_mean_prob!r}")

    crack_ids = np.zeros(xyz.shape[0], dtype=np.int32)
    idx = np.flatnonzero(probs >= threshold)
    if idx.size == 0:
        return crack_ids
    pts = xyz[idx]
    labels = euclidean_clusters(pts, radius)
    sizes = np.bincount(labels)
    # Tie-break key: rank of each cluster's lexicographically smallest point.
    lex = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
    lab_lex = labels[lex]
    first_pos = np.full(sizes.size, lex.size, dtype=np.int64)
    np.minimum.at(first_pos, lab_lex, np.arange(lex.size))
    big = sizes >= min_points
    if min_mean_prob > 0:
        mean = np.bincount(labels, weights=probs[idx].astype(np.float64)) / np.maximum(sizes, 1)
        big &= mean >= min_mean_prob
    keep = np.flatnonzero(big)
    if keep.size == 0:
        return crack_ids
    keep = keep[np.lexsort((first_pos[keep], -sizes[keep]))]
    new_id = np.zeros(sizes.size, dtype=np.int32)
    new_id[keep] = np.arange(1, keep.size + 1, dtype=np.int32)
    crack_ids[idx] = new_id[labels]
    return crack_ids
