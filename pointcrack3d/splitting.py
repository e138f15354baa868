"""Trace splitting of crack instances (``split_angle``, not in the paper).

Two cracks that cross or meet are one cluster, which again hits neither under the α rule, and one
row of the crack table. Each crack point gets the main axis of its 16 nearest crack neighbours of
its cluster within :data:`SPLIT_NEIGHBOURHOOD` · Δ_r (principal component analysis) and is *linear*
when that axis carries at least :data:`SPLIT_LINEARITY` of their spread, (λ1 − λ2) / λ1. Within a
cluster, linear points within Δ_r whose axes differ by at most ``split_angle`` degrees are linked:
a trace bending gently stays one piece, two traces meeting at a larger angle do not (the points
where they meet are not linear). Runs of at least max(Δ_n, :data:`SPLIT_MIN_POINTS`) linked points
are the pieces; every other point of the cluster joins the piece nearest to it along the cluster
(:func:`pointcrack3d.linkage.grow_clusters`). Pieces whose axes agree to within the angle join
again where they touch (the two edges of a wide crack) or lie on one line (the two halves of a
crack crossed by another). A cluster with fewer than two pieces (a wide crack is not linear at Δ_r)
stays whole.
"""

from __future__ import annotations

import numba
import numpy as np

from pointcrack3d.errors import BadInputError
from pointcrack3d.linkage import (
    _check_radius,
    _check_xyz,
    _grow_ranked,
    _ids_by_size,
    _per_point,
)

__all__ = ["split_traces"]

#: Trace splitting: neighbourhood radius of a point's axis, in units of Δ_r.
SPLIT_NEIGHBOURHOOD = 1.5


#: Trace splitting: least (λ1 − λ2) / λ1 of a linear point.
SPLIT_LINEARITY = 0.6


#: Trace splitting: fewest linked linear points in a piece (and at least Δ_n).
SPLIT_MIN_POINTS = 10


#: Trace splitting: neighbours looked at per point.
_SPLIT_K = 16


def _nearest_fill(pts: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``labels`` with each -1 replaced by the label of its nearest labelled point."""
    from pykdtree.kdtree import KDTree

    lost = labels < 0
    if lost.any():
        _, nearest = KDTree(pts[~lost]).query(pts[lost], k=1)
        labels = labels.copy()
        labels[lost] = labels[~lost][nearest.astype(np.int64)]
    return labels


@numba.njit(cache=True)
def _axes(pts: np.ndarray, nb: np.ndarray, near: np.ndarray):  # pragma: no cover - compiled
    """Main axis (M, 3) and linearity (λ1 − λ2) / λ1 (M,) of each point's neighbours ``nb``
    (``near``: within reach and in its cluster); linearity 0 with fewer than 5 neighbours,
    too few to tell a line from a blob."""
    m, k = nb.shape
    axis = np.zeros((m, 3))
    linearity = np.zeros(m)
    cov = np.empty((3, 3))
    for i in range(m):
        count = 0
        mean = np.zeros(3)
        for j in range(k):
            if near[i, j]:
                count += 1
                for a in range(3):
                    mean[a] += pts[nb[i, j], a]
        if count < 5:
            continue
        mean /= count
        cov[:] = 0.0
        for j in range(k):
            if near[i, j]:
                for a in range(3):
                    da = pts[nb[i, j], a] - mean[a]
                    for b in range(a, 3):
                        cov[a, b] += da * (pts[nb[i, j], b] - mean[b])
        for a in range(3):
            for b in range(a):
                cov[a, b] = cov[b, a]
        ev, vec = np.linalg.eigh(cov)
        axis[i] = vec[:, 2]
        if ev[2] > 0:
            linearity[i] = (ev[2] - ev[1]) / ev[2]
    return axis, linearity


def _join_collinear(
    pts: np.ndarray, piece: np.ndarray, cos: float, touching: np.ndarray
) -> np.ndarray:
    """Pieces 0..P-1 of one cluster joined where they belong to one trace: two pieces join
    when their main axes agree to within the split angle and they touch (``touching``: pairs
    of pieces within Δ_r of each other; the two edges of a wide crack) or the step between
    their centroids agrees with both axes too (a trace crossed by another, or broken by a
    wider stretch). Returns the group of each piece, 0..G-1, numbered by its first piece."""
    n = int(piece.max()) + 1
    centre = np.stack([pts[piece == p].mean(axis=0) for p in range(n)])
    axis = np.stack([np.linalg.eigh(np.cov(pts[piece == p].T))[1][:, 2] for p in range(n)])
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    touch = {(int(p), int(q)) for p, q in touching}
    for p in range(n):
        for q in range(p + 1, n):
            if abs(axis[p] @ axis[q]) < cos:
                continue
            step = centre[q] - centre[p]
            step /= max(float(np.linalg.norm(step)), 1e-300)
            if (p, q) in touch or min(abs(axis[p] @ step), abs(axis[q] @ step)) >= cos:
                parent[max(root(p), root(q))] = min(root(p), root(q))
    roots = np.array([root(p) for p in range(n)])
    return np.unique(roots, return_inverse=True)[1].ravel()


def _split_labels(
    pts: np.ndarray, labels: np.ndarray, radius: float, angle: float, min_piece: int
) -> np.ndarray:
    """Clusters 0..K-1 split where traces meet (module docstring), relabelled 0..K'-1."""
    from pykdtree.kdtree import KDTree
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    m = pts.shape[0]
    k = min(_SPLIT_K, m)
    if k < 2:
        return labels
    dist, nb = KDTree(pts).query(pts, k=k, distance_upper_bound=SPLIT_NEIGHBOURHOOD * radius)
    nb = nb.astype(np.int64)
    found = nb < m
    nb = np.where(found, nb, np.arange(m)[:, None])
    axis, linearity = _axes(pts, nb, found & (labels[nb] == labels[:, None]))
    linear = linearity >= SPLIT_LINEARITY
    cos = np.cos(np.radians(angle))
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(int(labels.max()) + 2))
    out = labels.astype(np.int64)
    next_label = int(labels.max()) + 1
    pos = np.empty(m, dtype=np.int64)  # a point's place in its cluster
    for cluster in range(bounds.size - 1):
        members = order[bounds[cluster] : bounds[cluster + 1]]
        lin = members[linear[members]]
        if lin.size < 2 * min_piece:
            continue
        # Linear points within Δ_r whose axes agree are one piece of a trace.
        pairs = cKDTree(pts[lin]).query_pairs(radius, output_type="ndarray")
        pairs = pairs[
            np.abs(np.einsum("ij,ij->i", axis[lin[pairs[:, 0]]], axis[lin[pairs[:, 1]]])) >= cos
        ]
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(lin.size,) * 2)
        piece = connected_components(graph, directed=False)[1]
        size = np.bincount(piece)
        if np.count_nonzero(size >= min_piece) < 2:
            continue
        big = size[piece] >= min_piece
        seeds = lin[big]
        sub = pts[members]
        pos[members] = np.arange(members.size)
        own = np.unique(piece[big], return_inverse=True)[1].ravel()
        grown, rank = _grow_ranked(sub, pos[seeds], own, radius)
        # A point linked to this cluster only through another one: its nearest point's piece.
        grown = _nearest_fill(sub, grown)
        # Pieces touching: neighbours within Δ_r that the growth gave different pieces.
        near = (dist[members] <= radius) & (labels[nb[members]] == cluster)
        a = np.repeat(grown, k)[near.ravel()]
        b = grown[pos[nb[members][near]]]
        touching = np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], 1)[a != b], axis=0)
        grown = _join_collinear(pts[seeds], rank[own], cos, touching)[grown]
        out[members] = np.where(grown == 0, cluster, next_label + grown - 1)
        next_label += int(grown.max())
    return np.unique(out, return_inverse=True)[1].ravel()


def split_traces(
    xyz: np.ndarray,
    crack_ids: np.ndarray,
    radius: float,
    split_angle: float = 30.0,
    min_points: int = 1,
) -> np.ndarray:
    """Crack instances split where traces cross or meet (module docstring, not in the paper).

    Args:
        xyz: Coordinates, (N, 3).
        crack_ids: Crack id per point, (N,); 0 = no crack.
        radius: Δ_r in metres, as the cracks were clustered at.
        split_angle: Largest angle in degrees between the axes of linked points, in (0, 90).
        min_points: Δ_n; pieces have at least max(Δ_n, :data:`SPLIT_MIN_POINTS`) points.

    Returns:
        Crack ids, (N,) int32, numbered as :func:`cluster_cracks` numbers them.
    """
    xyz = _check_xyz(xyz)
    radius = _check_radius(radius)
    crack_ids = _per_point(xyz, crack_ids, "crack_ids")
    if not np.isfinite(split_angle) or not 0 < split_angle < 90:
        raise BadInputError(None, f"split_angle must be in (0, 90) degrees, got {split_angle!r}")
    out = np.zeros(xyz.shape[0], dtype=np.int32)
    idx = np.flatnonzero(crack_ids > 0)
    if idx.size == 0:
        return out
    pts = xyz[idx]
    labels = np.unique(crack_ids[idx], return_inverse=True)[1].ravel()
    labels = _split_labels(
        pts, labels, radius, float(split_angle), max(int(min_points), SPLIT_MIN_POINTS)
    )
    out[idx] = _ids_by_size(pts, labels, np.ones(int(labels.max()) + 1, dtype=bool))
    return out
