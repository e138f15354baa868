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

**Seeded growth** (``seed_threshold``, Δ_S, not in the paper): single linkage joins two cracks
through any bridge of points above Δ_H, and a cluster shared by several cracks hits none of them
under the α rule (``metrics``). With Δ_S > Δ_H only the points at or above Δ_S are linked into
clusters, the *seeds*; each point between Δ_H and Δ_S then joins the seed cluster nearest to it
along a chain of crack points with steps of at most Δ_r (shortest path, exact: a multi-source
Dijkstra search over the same grid), and is dropped when no chain reaches a seed. Two seed
clusters never merge, however many faint points lie between them; the faint points still count
as crack points, so point recall is that of Δ_H. This is the hysteresis thresholding of edge
detection (Canny, 1986) with the faint points shared out by geodesic distance.

**Trace splitting** (``split_angle``, not in the paper): two cracks that cross or meet are one
cluster, which again hits neither under the α rule, and one row of the crack table. Each crack
point gets the main axis of its 16 nearest crack neighbours of its cluster within
:data:`SPLIT_NEIGHBOURHOOD` · Δ_r (principal component analysis) and is *linear* when that axis
carries at least :data:`SPLIT_LINEARITY` of their spread, (λ1 − λ2) / λ1. Within a cluster,
linear points within Δ_r whose axes differ by at most ``split_angle`` degrees are linked: a
trace bending gently stays one piece, two traces meeting at a larger angle do not (the points
where they meet are not linear). Runs of at least max(Δ_n, :data:`SPLIT_MIN_POINTS`) linked
points are the pieces; every other point of the cluster joins the piece nearest to it along the
cluster (:func:`grow_clusters`). Pieces whose axes agree to within the angle join again where
they touch (the two edges of a wide crack) or lie on one line (the two halves of a crack
crossed by another). A cluster with fewer than two pieces (a wide crack is not linear at Δ_r)
stays whole.
"""

from __future__ import annotations

import heapq

import numba
import numpy as np

from pointcrack3d.config import DetectionParams
from pointcrack3d.errors import BadInputError

__all__ = [
    "cluster_cracks",
    "euclidean_clusters",
    "grow_clusters",
    "mean_probabilities",
    "split_traces",
]

#: Trace splitting: neighbourhood radius of a point's axis, in units of Δ_r.
SPLIT_NEIGHBOURHOOD = 1.5
#: Trace splitting: least (λ1 − λ2) / λ1 of a linear point.
SPLIT_LINEARITY = 0.6
#: Trace splitting: fewest linked linear points in a piece (and at least Δ_n).
SPLIT_MIN_POINTS = 10
#: Trace splitting: neighbours looked at per point.
_SPLIT_K = 16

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


@numba.njit(cache=True)
def _grow_cells(
    xyz: np.ndarray,
    cell_keys: np.ndarray,
    cell_start: np.ndarray,
    offsets: np.ndarray,
    r2: float,
    label: np.ndarray,
) -> None:
    """Multi-source Dijkstra over the "distance <= sqrt(r2)" graph, in place on ``label``.

    Points sorted by cell, (M, 3); ``label >= 0`` marks seeds, -1 the points to be reached.
    Each reached point takes the label of its nearest seed by path length (ties: smaller label).
    Seeds keep their labels and paths may pass through them.
    """
    m = xyz.shape[0]
    n_cells = cell_keys.shape[0]
    n_off = offsets.shape[0]
    cell_of = np.empty(m, dtype=np.int64)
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
    is_seed = label >= 0
    dist = np.full(m, np.inf)
    heap = [(0.0, np.int64(0), np.int64(0))]
    heap.pop()
    for i in range(m):
        if is_seed[i]:
            dist[i] = 0.0
            heap.append((0.0, np.int64(label[i]), np.int64(i)))
    heapq.heapify(heap)
    while len(heap) > 0:
        d, lab, i = heapq.heappop(heap)
        if d != dist[i] or lab != label[i]:
            continue  # superseded by a shorter path (or an equal one from a smaller label)
        xi = xyz[i, 0]
        yi = xyz[i, 1]
        zi = xyz[i, 2]
        for k in range(n_off):
            nb = neighbours[cell_of[i], k]
            if nb < 0:
                continue
            for j in range(cell_start[nb], cell_start[nb + 1]):
                if is_seed[j]:
                    continue
                dx = xyz[j, 0] - xi
                dy = xyz[j, 1] - yi
                dz = xyz[j, 2] - zi
                d2 = dx * dx + dy * dy + dz * dz
                if d2 > r2:
                    continue
                nd = d + np.sqrt(d2)
                if nd < dist[j] or (nd == dist[j] and lab < label[j]):
                    dist[j] = nd
                    label[j] = lab
                    heapq.heappush(heap, (nd, lab, j))


def _check_xyz(xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise BadInputError(None, f"xyz must have shape (M, 3), got {xyz.shape}")
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz)).any(axis=1).sum())
        raise BadInputError(None, f"xyz holds {bad} point(s) with NaN or infinite coordinates")
    return xyz


def _grid(xyz: np.ndarray, radius: float):
    """Points sorted into cubic cells a hair larger than ``radius``.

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
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    sorted_xyz = xyz[order]
    first = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    cell_keys = keys[first]
    cell_start = np.append(first, m).astype(np.int64)
    return order, sorted_xyz, cell_keys, cell_start, dims


def _offsets(dims: np.ndarray, forward_only: bool) -> np.ndarray:
    """Key offsets of the 13 forward neighbour cells, or of all 27 cells (itself included)."""
    steps = [
        (dx, dy, dz)
        for dx in (-1, 0, 1)
        for dy in (-1, 0, 1)
        for dz in (-1, 0, 1)
        if not forward_only or (dx, dy, dz) > (0, 0, 0)
    ]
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
    xyz = _check_xyz(xyz)
    radius = _check_radius(radius)
    m = xyz.shape[0]
    if m == 0:
        return np.zeros(0, dtype=np.int64)

    order, sorted_xyz, cell_keys, cell_start, dims = _grid(xyz, radius)
    offsets = _offsets(dims, forward_only=True)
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


def grow_clusters(xyz: np.ndarray, labels: np.ndarray, radius: float) -> np.ndarray:
    """Grow labelled seed points into unlabelled ones along chains of short steps, exactly.

    Every unlabelled point (-1) that a chain of points with steps of at most ``radius``
    (inclusive) links to a seed takes the label of the seed nearest to it along such chains
    (shortest path length; equal lengths go to the smaller label); points no chain reaches stay
    -1. Seeds keep their labels, and chains may pass through seeds of any label.

    Args:
        xyz: Coordinates, (M, 3).
        labels: Seed label per point, (M,) integers: >= 0 seed, -1 to be assigned.
        radius: Longest step in metres, > 0.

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
    order, sorted_xyz, cell_keys, cell_start, dims = _grid(xyz, radius)
    sorted_labels = labels[order]
    _grow_cells(
        sorted_xyz,
        cell_keys,
        cell_start,
        _offsets(dims, forward_only=False),
        radius**2,
        sorted_labels,
    )
    out = np.empty_like(labels)
    out[order] = sorted_labels
    return out


def _lex_first(pts: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Per cluster 0..n-1, the lexicographic (x, y, z) rank of its smallest point."""
    lex = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
    first_pos = np.full(n, lex.size, dtype=np.int64)
    np.minimum.at(first_pos, labels[lex], np.arange(lex.size))
    return first_pos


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


def mean_probabilities(labels: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """Mean of ``probs`` over the points of each label 0..max(labels) (0 where a label has
    no point), float64: what Δ_p is compared with."""
    counts = np.bincount(labels)
    return np.bincount(labels, weights=probs.astype(np.float64)) / np.maximum(counts, 1)


def cluster_cracks(
    xyz: np.ndarray, probs: np.ndarray, params: DetectionParams = DetectionParams()
) -> np.ndarray:
    """Crack instance ids from per-point crack probabilities (paper §III-C).

    Points with ``probs >= params.threshold`` are clustered by :func:`euclidean_clusters`; or,
    with seeded growth, the points at or above ``params.seed_threshold`` are, and the others
    join them by :func:`grow_clusters` (module docstring). Clusters with fewer than
    ``params.min_points`` points, or whose points' mean probability is below
    ``params.min_mean_prob``, become 0; with a ``params.split_angle``, the clusters left are
    split where traces meet (module docstring). Ids run 1..K by size, largest first; ties go to
    the cluster whose lexicographically smallest (x, y, z) point is smaller, so the ids do not
    depend on the order of the points.

    Args:
        xyz: Coordinates, (N, 3).
        probs: Crack probability per point, (N,); NaN is an error.
        params: Δ_H, Δ_r, Δ_n, Δ_p, Δ_S and the split angle (the paper's Table V by default).

    Returns:
        Crack ids, (N,) int32: 0 = no crack, 1..K = crack instance.
    """
    xyz = _check_xyz(xyz)
    probs = _per_point(xyz, probs, "probs")
    if np.isnan(probs).any():
        raise BadInputError(None, f"probs holds {int(np.isnan(probs).sum())} NaN value(s)")
    if not isinstance(params, DetectionParams):
        raise BadInputError(None, f"params must be DetectionParams, got {type(params).__name__}")
    radius = params.radius
    crack_ids = np.zeros(xyz.shape[0], dtype=np.int32)
    idx = np.flatnonzero(probs >= params.threshold)
    if idx.size == 0:
        return crack_ids
    pts = xyz[idx]
    if not params.seeded:
        labels = euclidean_clusters(pts, radius)
    else:
        seed = probs[idx] >= params.seed_threshold
        if not seed.any():
            return crack_ids
        seed_labels = euclidean_clusters(pts[seed], radius)
        labels = _grow_ranked(pts, np.flatnonzero(seed), seed_labels, radius)[0]
        reached = labels >= 0
        idx, pts, labels = idx[reached], pts[reached], labels[reached]
    sizes = np.bincount(labels)
    big = sizes >= params.min_points
    if params.min_mean_prob > 0:
        big &= mean_probabilities(labels, probs[idx]) >= params.min_mean_prob
    crack_ids[idx] = _ids_by_size(pts, labels, big)
    if params.split_angle and big.any():
        return split_traces(xyz, crack_ids, radius, params.split_angle, params.min_points)
    return crack_ids
