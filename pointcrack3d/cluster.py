"""Crack instances from per-point probabilities (paper §III-C, steps 2–4).

Points with ``prob >= threshold`` (Δ_H) are crack points; two crack points belong to one crack
when a chain of crack points links them with every step at most ``radius`` (Δ_r) long; cracks
with fewer than ``min_points`` (Δ_n) points are dropped.

The partition is exact (:mod:`pointcrack3d.linkage`). Gap joining, which joins pieces of a
crack across gaps, is in :mod:`pointcrack3d.joining`; trace splitting, which cuts crossing
cracks apart, in :mod:`pointcrack3d.splitting`.

**Seeded growth** (``seed_threshold``, Δ_S, not in the paper): single linkage joins two cracks
through any bridge of points above Δ_H, and a cluster shared by several cracks hits none of them
under the α rule (``metrics``). With Δ_S > Δ_H only the points at or above Δ_S are linked into
clusters, the *seeds*; each point between Δ_H and Δ_S then joins the seed cluster nearest to it
along a chain of crack points with steps of at most Δ_r (shortest path, exact: a multi-source
Dijkstra search over the same grid), and is dropped when no chain reaches a seed. Two seed
clusters never merge, however many faint points lie between them; the faint points still count
as crack points, so point recall is that of Δ_H. This is the hysteresis thresholding of edge
detection (Canny, 1986) with the faint points shared out by geodesic distance.
"""

from __future__ import annotations

import numpy as np

from pointcrack3d.config import DetectionParams
from pointcrack3d.errors import BadInputError
from pointcrack3d.joining import join_gaps
from pointcrack3d.linkage import (
    _check_xyz,
    _grow_ranked,
    _ids_by_size,
    _per_point,
    euclidean_clusters,
    grow_clusters,
)
from pointcrack3d.splitting import split_traces

__all__ = [
    "cluster_cracks",
    "euclidean_clusters",
    "grow_clusters",
    "mean_probabilities",
    "split_traces",
]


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
    join them by :func:`grow_clusters` (module docstring). With a ``params.join_gap``, pieces
    whose ends face each other across a gap are joined (:mod:`pointcrack3d.joining`). Clusters
    with fewer than ``params.min_points`` points, or whose points' mean probability is below
    ``params.min_mean_prob``, become 0; with a ``params.split_angle``, the clusters left are
    split where traces meet (module docstring). Ids run 1..K by size, largest first; ties go to
    the cluster whose lexicographically smallest (x, y, z) point is smaller, so the ids do not
    depend on the order of the points.

    Args:
        xyz: Coordinates, (N, 3).
        probs: Crack probability per point, (N,); NaN is an error.
        params: The detection values (the paper's Table V by default).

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
    if params.join_gap > 0:
        labels = join_gaps(pts, labels, params.join_gap, params.join_angle)
    sizes = np.bincount(labels)
    big = sizes >= params.min_points
    if params.min_mean_prob > 0:
        big &= mean_probabilities(labels, probs[idx]) >= params.min_mean_prob
    crack_ids[idx] = _ids_by_size(pts, labels, big)
    if params.split_angle and big.any():
        return split_traces(xyz, crack_ids, params.split_angle, params.min_points)
    return crack_ids
