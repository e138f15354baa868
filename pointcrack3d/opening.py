"""A crack's traces in its own plane and the opening widths along them.

Steps 3–4 of :mod:`pointcrack3d.measure` (the method is described there), on a crack's points
projected onto its plane, (n, 2), and its skeleton (:mod:`pointcrack3d.skeleton`).
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numpy as np
from scipy.ndimage import minimum_filter1d
from scipy.spatial import cKDTree

from pointcrack3d.skeleton import _arc, _smooth, skeleton_2d

__all__ = ["Traces", "trace_2d"]


#: Trace stations whose neighbourhoods are gathered at once (bounds memory on huge cracks).
STATION_BLOCK = 256


#: An unseen stretch counts at a station only where the UNSEEN_RUN stations on either side
#: (about a point spacing apart) see one as well.
UNSEEN_RUN = 4


class _Lips(NamedTuple):
    """What a station looks through for the crack's lips (:mod:`pointcrack3d.measure`, step 4)."""

    tree: cKDTree  # the crack's projected points, then those of the points around it
    is_lip: np.ndarray  # per point of the tree: True for the surface's, False for a crack's
    spacing: float  # s: the larger of delta and the surface's own point spacing
    reach: float  # farthest past a station's edge that it looks


def _slab_widths(
    tree: cKDTree,
    trace: np.ndarray,
    d_path: np.ndarray,
    inner: np.ndarray,
    delta: float,
    step: int,
    cell: float,
    lips: _Lips | None = None,
) -> np.ndarray:
    """Opening width at trace stations: extent of the projected points (those of ``tree``)
    across the trace, plus ``cell`` (delta for a station of one point; a station with none is
    left out), plus the unseen opening past its edges when ``lips`` are given
    (:mod:`pointcrack3d.measure`, step 4).

    A station's points are those within delta / 2 along the trace tangent and within twice the
    local half-width D (plus 2 delta) across it, so other parts of the crack are not counted.
    """
    stations = np.flatnonzero(inner)[::step]
    n = trace.shape[0]
    tangent = trace[np.minimum(stations + 1, n - 1)] - trace[np.maximum(stations - 1, 0)]
    norm = np.linalg.norm(tangent, axis=1)
    tangent = tangent / np.where(norm > 0, norm, 1.0)[:, None]
    reach = 2.0 * d_path[stations] + 2.0 * delta
    q = tree.data
    blocks = [slice(i, i + STATION_BLOCK) for i in range(0, stations.size, STATION_BLOCK)]
    widths = [
        _station_widths(q, tree, trace[stations[b]], reach[b], tangent[b], delta, cell, lips)
        for b in blocks
    ]
    if not widths:
        return np.full(1, delta)
    seen, unseen = np.concatenate(widths, axis=1)
    if not seen.size:
        return np.full(1, delta)
    # An unseen stretch counts where the stations on either side see one too.
    return seen + minimum_filter1d(unseen, 2 * UNSEEN_RUN + 1, mode="nearest")


def _station_widths(
    q: np.ndarray,
    tree: cKDTree,
    centre: np.ndarray,
    reach: np.ndarray,
    tangent: np.ndarray,
    delta: float,
    cell: float,
    lips: _Lips | None = None,
) -> np.ndarray:
    """Widths seen and unseen, (2, n), of the n stations of a block (see :func:`_slab_widths`)
    that hold a point."""
    balls = tree.query_ball_point(centre, reach, return_sorted=False)
    sizes = np.fromiter((len(b) for b in balls), dtype=np.int64, count=len(balls))
    station = np.repeat(np.arange(len(balls)), sizes)
    members = np.fromiter(itertools.chain.from_iterable(balls), np.int64, int(sizes.sum()))
    rel = q[members] - centre[station]
    along = rel[:, 0] * tangent[station, 0] + rel[:, 1] * tangent[station, 1]
    inside = np.abs(along) <= 0.5 * delta
    station = station[inside]
    # Across the trace: the tangent turned a quarter turn anticlockwise.
    off = rel[inside, 1] * tangent[station, 0] - rel[inside, 0] * tangent[station, 1]
    count = np.bincount(station, minlength=len(balls))
    seen = np.flatnonzero(count)
    count = count[seen]
    if count.size == 0:
        return np.zeros((2, 0))
    first = np.concatenate([[0], np.cumsum(count)[:-1]])  # off is in station order
    top, bottom = np.maximum.reduceat(off, first), np.minimum.reduceat(off, first)
    width = np.where(count >= 2, top - bottom + cell, delta)
    if lips is None:
        return np.stack([width, np.zeros_like(width)])
    normal, at = np.column_stack([-tangent[seen, 1], tangent[seen, 0]]), centre[seen]
    unseen = _unseen(lips, at, normal, top) + _unseen(lips, at, -normal, -bottom)
    return np.stack([width, unseen])


def _unseen(lips: _Lips, centre: np.ndarray, normal: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Unseen opening past each station's edge, at ``edge`` along ``normal`` from its centre.

    The station looks along ``normal`` in steps of s / 2 from 1.5 s past the edge, up to the
    reach; a point within 0.75 s of a step stops it. When the first such point is the surface's
    and more than 2 s past the edge, the stretch less s is returned, else 0.
    """
    s = lips.spacing
    t = 0.5 * s * np.arange(3, int(math.ceil(lips.reach / (0.5 * s))) + 1)
    if not t.size:
        return np.zeros(len(centre))
    at = centre[:, None, :] + normal[:, None, :] * (edge[:, None, None] + t[None, :, None])
    d, i = lips.tree.query(at.reshape(-1, 2), distance_upper_bound=0.75 * s)
    hit = np.isfinite(d).reshape(len(centre), t.size)
    j = np.argmax(hit, axis=1)  # the first step that stopped, 0 when none did
    row = np.arange(len(centre))
    first = np.minimum(i.reshape(len(centre), t.size)[row, j], lips.tree.n - 1)
    lip = hit[row, j] & lips.is_lip[first]
    return np.where(lip & (t[j] > 2 * s), t[j] - s, 0.0)


def _lips(
    q: np.ndarray,
    around: tuple[np.ndarray, np.ndarray, float],
    shift: np.ndarray,
    delta: float,
) -> _Lips:
    """What the width stations look through for the lips: the crack's points and those
    around it that a look can reach (in the crack's box widened by the reach)."""
    xy, surface, reach = around
    box = np.all((xy >= q.min(axis=0) - reach - delta)
                 & (xy <= q.max(axis=0) + reach + delta), axis=1)  # fmt: skip
    is_lip = np.concatenate([np.zeros(len(q), dtype=bool), surface[box]])
    both = cKDTree(np.vstack([q, xy[box]]) - shift)
    # The surface's own spacing (from up to 2000 of its points): a look must not slip between
    # surface points sparser than delta.
    probe = np.flatnonzero(is_lip)[:: max(1, int(is_lip.sum()) // 2000)]
    gap = float(np.median(both.query(both.data[probe], k=2)[0][:, 1])) if probe.size else 0.0
    return _Lips(both, is_lip, max(delta, gap), reach)


class Traces(NamedTuple):
    """A crack's traces in its plane, in the projections' coordinates, lengths in metres.

    Attributes:
        main: The main trace, smoothed, (m, 2).
        branches: Each branch, smoothed, from where it joins, (k, 2).
        length: The main trace's length, tip to tip (less δ: the mask reaches δ/2 past a tip).
        total_length: ``length`` and every branch's (less δ/2 each, at its tip).
        widths: The opening widths at the stations along the main trace and the branches.
    """

    main: np.ndarray
    branches: list[np.ndarray]
    length: float
    total_length: float
    widths: np.ndarray


def _length(trace: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(trace, axis=0), axis=1).sum())


def trace_2d(
    q: np.ndarray,
    spacing: float = 0.0,
    around: tuple[np.ndarray, np.ndarray, float] | None = None,
    branches: bool = True,
) -> Traces:
    """The traces and widths of projected points ``q`` (n, 2) (:mod:`pointcrack3d.skeleton`,
    :mod:`pointcrack3d.measure` steps 3–4); ``spacing``: the crack points' own spacing in 3D
    (0: unknown); ``around``: the projections of the points around the crack, which of them
    are the surface's, and how far to look for a lip, or None; ``branches``: look for
    branches."""
    sk = skeleton_2d(q, spacing, branches)
    if sk is None:
        return Traces(np.asarray(q, dtype=np.float64)[:1].copy(), [], 0.0, 0.0, np.zeros(1))
    mask, dist, delta = sk.mask, sk.dist, sk.delta
    lips = None
    if around is not None and len(around[0]) >= 2:
        lips = _lips(sk.tree.data + mask.shift, around, mask.shift, delta)
    step = max(1, int(delta / mask.h))
    traces, widths = [], []
    for k, path in enumerate(sk.paths):
        d_path = dist[path]
        half = max(1, int(round(max(2 * mask.h, float(np.median(d_path))) / mask.h)))
        trace = _smooth(mask.xy[path], half)
        s = _arc(mask.xy[path])
        # End caps: no station closer to a tip than D; a branch's none inside the opening it
        # joins either.
        start = d_path if k == 0 else d_path + d_path[0]
        inner = (s >= start) & (s[-1] - s >= d_path)
        if k == 0 and not inner.any():
            inner[:] = True
        if inner.any():
            widths.append(_slab_widths(sk.tree, trace, d_path, inner, delta, step, sk.cell, lips))
        traces.append(trace + mask.shift)
    length = max(0.0, _length(traces[0]) - delta)
    total = length + sum(max(0.0, _length(t) - 0.5 * delta) for t in traces[1:])
    return Traces(traces[0], traces[1:], length, total, np.concatenate(widths))
