"""Gap joining (``join_gap``, not in the paper): pieces of one crack joined across gaps.

Single linkage at Δ_r breaks a crack wherever its points thin out or an overhang hides a
stretch. Each piece of at least :data:`JOIN_MIN_POINTS` points has two *ends*: its point
farthest from its centroid and the point farthest from that one. An end's *direction* is the
main axis of the piece's points within :data:`END_REACH` of it (at most half the piece's
length; principal component analysis), pointing out of the piece. Two ends of different pieces
at most ``join_gap`` apart *face each other* when the step from one to the other differs by at
most ``join_angle`` degrees from the first end's direction, and the step back from the second's.
Facing ends are matched greedily, the closest pair first, each end at most once, and the pieces
of a matched pair become one: a crack broken into three pieces is joined end to end, while two
parallel cracks side by side, whose ends face sideways, and a crack ending beside another one's
middle, which has no end there, stay apart.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["join_gaps", "joinable_ends", "match_ends", "piece_ends"]

#: Fewest points of a piece that gap joining looks at (fewer give no direction).
JOIN_MIN_POINTS = 3
#: Farthest in metres from an end that the points giving its direction lie.
END_REACH = 0.1


def _per_label_argmax(values: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Per label 0..n-1, the index of its largest value (the first of equals)."""
    order = np.lexsort((np.arange(values.size), -values, labels))
    first = np.searchsorted(labels[order], np.arange(n))
    return order[np.minimum(first, order.size - 1)]


def _sums(pts: np.ndarray, group: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per group 0..n-1: point count, mean (n, 3) and covariance sums (n, 3, 3)."""
    count = np.bincount(group, minlength=n).astype(np.float64)
    mean = np.stack([np.bincount(group, pts[:, a], minlength=n) for a in range(3)], axis=1)
    mean /= np.maximum(count, 1)[:, None]
    rel = [pts[:, a] - mean[group, a] for a in range(3)]  # by axis: a third of the memory
    cov = np.empty((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(group, rel[a] * rel[b], minlength=n)
    return count, mean, cov


def _sq_dist(pts: np.ndarray, centres: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Squared distance of each point to its group's centre, an axis at a time."""
    out = np.zeros(len(pts))
    for a in range(3):
        d = pts[:, a] - centres[group, a]
        out += np.square(d, out=d)
    return out


def piece_ends(pts: np.ndarray, labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The two ends (n, 2, 3) of pieces 0..n-1 and their outward directions (n, 2, 3)
    (module docstring); pieces with fewer than 2 points get NaN."""
    _, centre, whole = _sums(pts, labels, n)
    a = pts[_per_label_argmax(_sq_dist(pts, centre, labels), labels, n)]
    b = pts[_per_label_argmax(_sq_dist(pts, a, labels), labels, n)]
    reach = np.minimum(END_REACH, 0.5 * np.linalg.norm(b - a, axis=1))
    ends = np.stack([a, b], axis=1)
    dirs = np.empty((n, 2, 3))
    for k in range(2):
        near = _sq_dist(pts, ends[:, k], labels) <= reach[labels] ** 2
        count, mean, cov = _sums(pts[near], labels[near], n)
        few = count < 3
        cov[few], mean[few] = whole[few], centre[few]
        axis = np.linalg.eigh(cov)[1][:, :, 2]
        out = ends[:, k] - mean
        still = ~out.any(axis=1)
        out[still] = ends[still, k] - centre[still]
        sign = np.where(np.einsum("ij,ij->i", axis, out) >= 0, 1.0, -1.0)
        dirs[:, k] = axis * sign[:, None]
    return ends, dirs


def join_gaps(pts: np.ndarray, labels: np.ndarray, gap: float, angle: float) -> np.ndarray:
    """Pieces ``labels`` (0..K-1 per point of ``pts``) joined across gaps of at most ``gap``
    metres where their ends face each other to within ``angle`` degrees (module docstring).

    Returns:
        Labels 0..K'-1, each group numbered by its smallest piece label.
    """
    n = int(labels.max(initial=-1)) + 1
    if n < 2 or gap <= 0:
        return labels
    sizes = np.bincount(labels, minlength=n)
    if np.count_nonzero(sizes >= JOIN_MIN_POINTS) < 2:
        return labels
    ends, dirs = joinable_ends(pts, labels, sizes)
    return match_ends(ends, dirs, sizes, gap, angle)[labels]


def joinable_ends(
    pts: np.ndarray, labels: np.ndarray, sizes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`piece_ends` of the pieces 0..K-1 of at least :data:`JOIN_MIN_POINTS` points
    (``sizes``: each piece's count), NaN for the others: (K, 2, 3) each."""
    n = sizes.size
    pieces = np.flatnonzero(sizes >= JOIN_MIN_POINTS)
    ends = np.full((n, 2, 3), np.nan)
    dirs = np.full((n, 2, 3), np.nan)
    if pieces.size:
        use = sizes[labels] >= JOIN_MIN_POINTS
        rank = np.full(n, -1)
        rank[pieces] = np.arange(pieces.size)
        ends[pieces], dirs[pieces] = piece_ends(pts[use], rank[labels[use]], pieces.size)
    return ends, dirs


def match_ends(
    ends: np.ndarray, dirs: np.ndarray, sizes: np.ndarray, gap: float, angle: float
) -> np.ndarray:
    """The group of each piece 0..K-1 (numbered by its smallest piece), from the pieces'
    :func:`piece_ends` ``ends`` and ``dirs`` (K, 2, 3) and point counts ``sizes`` (K,):
    facing ends at most ``gap`` apart matched greedily, closest first (module docstring)."""
    from scipy.spatial import cKDTree

    n = sizes.size
    pieces = np.flatnonzero(sizes >= JOIN_MIN_POINTS)
    if n < 2 or gap <= 0 or pieces.size < 2:
        return np.arange(n)
    ends, dirs = ends[pieces].reshape(-1, 3), dirs[pieces].reshape(-1, 3)
    owner = np.repeat(pieces, 2)
    pairs = cKDTree(ends).query_pairs(gap, output_type="ndarray")
    pairs = pairs[owner[pairs[:, 0]] != owner[pairs[:, 1]]]
    step = ends[pairs[:, 1]] - ends[pairs[:, 0]]
    length = np.linalg.norm(step, axis=1)
    unit = step / np.maximum(length, 1e-12)[:, None]
    cos = math.cos(math.radians(angle))
    facing = (np.einsum("ij,ij->i", dirs[pairs[:, 0]], unit) >= cos) & (
        np.einsum("ij,ij->i", dirs[pairs[:, 1]], -unit) >= cos
    )
    pairs, length = pairs[facing], length[facing]
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    used = np.zeros(ends.shape[0], dtype=bool)
    for i, j in pairs[np.lexsort((pairs[:, 1], pairs[:, 0], length))]:
        if used[i] or used[j]:
            continue
        ri, rj = root(int(owner[i])), root(int(owner[j]))
        if ri == rj:
            continue
        used[i] = used[j] = True
        parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([root(p) for p in range(n)])
    return np.unique(roots, return_inverse=True)[1].ravel()
