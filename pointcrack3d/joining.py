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

__all__ = ["join_gaps"]

#: Fewest points of a piece that gap joining looks at (fewer give no direction).
JOIN_MIN_POINTS = 3
#: Farthest in metres from an end that the points giving its direction lie.
END_REACH = 0.1


def _ends(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two ends (2, 3) of one piece's points and their outward directions (2, 3)."""
    centre = pts.mean(axis=0)
    a = pts[np.argmax(((pts - centre) ** 2).sum(axis=1))]
    b = pts[np.argmax(((pts - a) ** 2).sum(axis=1))]
    reach = min(END_REACH, 0.5 * float(np.linalg.norm(b - a)))
    ends, dirs = np.stack([a, b]), np.zeros((2, 3))
    for k, end in enumerate(ends):
        near = pts[((pts - end) ** 2).sum(axis=1) <= reach * reach]
        if len(near) < 3:
            near = pts
        mean = near.mean(axis=0)
        axis = np.linalg.eigh(np.cov((near - mean).T))[1][:, 2]
        out = end - mean
        if not out.any():
            out = end - centre
        dirs[k] = axis if axis @ out >= 0 else -axis
    return ends, dirs


def join_gaps(pts: np.ndarray, labels: np.ndarray, gap: float, angle: float) -> np.ndarray:
    """Pieces ``labels`` (0..K-1 per point of ``pts``) joined across gaps of at most ``gap``
    metres where their ends face each other to within ``angle`` degrees (module docstring).

    Returns:
        Labels 0..K'-1, each group numbered by its smallest piece label.
    """
    from scipy.spatial import cKDTree

    n = int(labels.max(initial=-1)) + 1
    if n < 2 or gap <= 0:
        return labels
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    pieces = np.flatnonzero(np.diff(bounds) >= JOIN_MIN_POINTS)
    if pieces.size < 2:
        return labels
    ends = np.empty((pieces.size, 2, 3))
    dirs = np.empty((pieces.size, 2, 3))
    for k, p in enumerate(pieces):
        ends[k], dirs[k] = _ends(pts[order[bounds[p] : bounds[p + 1]]])
    ends, dirs = ends.reshape(-1, 3), dirs.reshape(-1, 3)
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
    return np.unique(roots, return_inverse=True)[1].ravel()[labels]
