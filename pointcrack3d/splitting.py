"""Trace splitting (``split_angle``, not in the paper): cracks that cross are cut apart.

Two cracks that cross or touch are one cluster of crack points, which hits neither under the α
rule and is one row of the crack table. Each cluster's points are projected onto its plane (the
least principal axis of its points is the normal) and its skeleton is found there
(:mod:`pointcrack3d.skeleton`): the main trace, its branches and the junctions where they meet.
At each junction the arms that continue one another to within ``split_angle`` degrees are one
trace; two traces that run on through a junction are two cracks, and a branch (an arm that no
other continues) stays with the longest trace it meets: a crossing is cut, a branching or
bending crack is not. Each point of the cluster goes with the skeleton pixel nearest to it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pointcrack3d.errors import BadInputError
from pointcrack3d.linkage import _check_xyz, _ids_by_size, _per_point
from pointcrack3d.skeleton import crack_groups, pca_axes, skeleton_2d

__all__ = ["split_cluster", "split_traces"]


def split_cluster(pts: np.ndarray, angle: float) -> np.ndarray:
    """The cracks of one cluster's points ``pts`` (m, 3) (module docstring): a group per
    point, 0..G-1 (all 0 when nothing is cut)."""
    zero = np.zeros(len(pts), dtype=np.int64)
    if len(pts) < 3:
        return zero
    q = (pts - pts.mean(axis=0)) @ pca_axes(pts)[:, :2]
    spacing = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1]))
    sk = skeleton_2d(q, spacing)
    if sk is None or not sk.attach:
        return zero
    arms = crack_groups(sk, angle)
    if max(g for _, g in arms) == 0:
        return zero
    pixels = np.concatenate([pix for pix, _ in arms])
    group = np.concatenate([np.full(pix.size, g) for pix, g in arms])
    nearest = cKDTree(sk.mask.xy[pixels]).query(q - sk.mask.shift)[1]
    return np.unique(group[nearest], return_inverse=True)[1].ravel()


def split_traces(
    xyz: np.ndarray,
    crack_ids: np.ndarray,
    split_angle: float = 30.0,
    min_points: int = 1,
) -> np.ndarray:
    """Crack instances cut where traces cross (module docstring, not in the paper).

    Args:
        xyz: Coordinates, (N, 3).
        crack_ids: Crack id per point, (N,); 0 = no crack.
        split_angle: Largest angle in degrees between two arms of one trace, in (0, 90).
        min_points: Δ_n: clusters of fewer than twice as many points are not cut.

    Returns:
        Crack ids, (N,) int32, numbered as :func:`~pointcrack3d.cluster.cluster_cracks`
        numbers them.
    """
    xyz = _check_xyz(xyz)
    crack_ids = _per_point(xyz, crack_ids, "crack_ids")
    if not np.isfinite(split_angle) or not 0 < split_angle < 90:
        raise BadInputError(None, f"split_angle must be in (0, 90) degrees, got {split_angle!r}")
    out = np.zeros(xyz.shape[0], dtype=np.int32)
    idx = np.flatnonzero(crack_ids > 0)
    if idx.size == 0:
        return out
    pts = xyz[idx]
    labels = np.unique(crack_ids[idx], return_inverse=True)[1].ravel()
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(int(labels.max()) + 2))
    new = labels.astype(np.int64)
    next_label = int(labels.max()) + 1
    for cluster in range(bounds.size - 1):
        members = order[bounds[cluster] : bounds[cluster + 1]]
        if members.size < 2 * max(int(min_points), 1):
            continue
        group = split_cluster(pts[members], float(split_angle))
        if group.max() > 0:
            new[members] = np.where(group == 0, cluster, next_label + group - 1)
            next_label += int(group.max())
    new = np.unique(new, return_inverse=True)[1].ravel()
    out[idx] = _ids_by_size(pts, new, np.ones(int(new.max()) + 1, dtype=bool))
    return out
