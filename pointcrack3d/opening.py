"""A crack's traces in its own plane and the opening widths along them.

Steps 3–4 of :mod:`pointcrack3d.measure` (the method is described there), on a crack's points
projected onto its plane, (n, 2), and its skeleton (:mod:`pointcrack3d.skeleton`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numba
import numpy as np
from scipy.ndimage import minimum_filter1d

from pointcrack3d.bounds import bounds
from pointcrack3d.sampling import hash_bound
from pointcrack3d.skeleton import _arc, _smooth, skeleton_2d

if TYPE_CHECKING:
    from pointcrack3d.measure import Around

__all__ = ["Traces", "trace_2d"]


#: Most cells along a side of a :class:`_Grid` (bounds its memory on huge cracks).
GRID_SPAN = 1024


#: Surface points around a crack (about) whose nearest neighbours give its spacing.
SPACING_PROBES = 2000


#: An unseen stretch counts at a station only where the UNSEEN_RUN stations on either side
#: (about a point spacing apart) see one as well.
UNSEEN_RUN = 4


class _Grid:
    """Points (n, 2) binned in square cells of side at least ``side`` (at most
    :data:`GRID_SPAN` along a side), sorted by cell (``order``; ``where``: each point's
    position in it), for the station kernels."""

    def __init__(self, pts: np.ndarray, side: float) -> None:
        pts = np.ascontiguousarray(pts, dtype=np.float64)
        self.lo, top = bounds(pts)
        side = max(side, float(np.max(top - self.lo)) / GRID_SPAN, 1e-9)
        index = np.int32 if len(pts) < 2**31 else np.int64
        # a counting sort by cell, rows of cells along x: a stable argsort's order in O(n)
        self.order, self.where, self.pts, self.start, nx, ny = _by_cell(
            pts, self.lo, side, index(0)
        )
        self.shape = np.array([nx, ny])
        self.side = side
        self._stamp, self.visits = None, 0

    def cells(self) -> tuple:
        return self.pts, self.start, self.lo, self.side, self.shape[0], self.shape[1]

    @property
    def stamp(self) -> np.ndarray:
        if self._stamp is None:
            self._stamp = np.full(self.start.size - 1, -1, dtype=np.int32)  # station ids
        return self._stamp


@numba.njit(cache=True, nogil=True)
def _by_cell(pts, lo, side, like):  # pragma: no cover - compiled
    """:class:`_Grid`'s arrays: the order of ``pts`` by cell and each point's position in it
    (cell (i, j) of side ``side`` from the lowest corner ``lo`` at key i * ny + j, equal keys
    in their order), the points in that order, the first position of each key (of ``like``'s
    type) and one past the last, nx and ny."""
    n = pts.shape[0]
    key = np.empty(n, dtype=np.int64)
    nx = ny = 0
    for p in range(n):
        i = np.int64(np.floor((pts[p, 0] - lo[0]) / side))
        j = np.int64(np.floor((pts[p, 1] - lo[1]) / side))
        key[p] = i
        nx, ny = max(nx, i + 1), max(ny, j + 1)
    start = np.zeros(nx * ny + 1, dtype=type(like))
    for p in range(n):
        key[p] = key[p] * ny + np.int64(np.floor((pts[p, 1] - lo[1]) / side))
        start[key[p] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    where = np.empty(n, dtype=np.int64)
    out = np.empty((n, 2))
    for p in range(n):
        at = fill[key[p]]
        fill[key[p]] += 1
        order[at], where[p] = p, at
        out[at, 0], out[at, 1] = pts[p, 0], pts[p, 1]
    return order, where, out, start, nx, ny


@numba.njit(cache=True, nogil=True)
def _nearest_other(pts, start, lo, side, nx, ny, probes):
    """Distance from each of the grid points ``probes`` (positions in its order) to the
    nearest other grid point, searched ring by ring of cells."""
    out = np.full(probes.shape[0], np.inf)
    for n in range(probes.shape[0]):
        p = probes[n]
        x, y = pts[p, 0], pts[p, 1]
        gi = int(np.floor((x - lo[0]) / side))
        gj = int(np.floor((y - lo[1]) / side))
        best = np.inf
        ring = 0
        while ring <= max(nx, ny):
            # every point beyond this ring is farther than ring * side
            if best < np.inf and ring - 1 > 0 and (ring - 1) * side >= math.sqrt(best):
                break
            for i in range(gi - ring, gi + ring + 1):
                if i < 0 or i >= nx:
                    continue
                edge_row = i == gi - ring or i == gi + ring
                for j in range(gj - ring, gj + ring + 1):
                    if j < 0 or j >= ny or not (edge_row or j == gj - ring or j == gj + ring):
                        continue
                    c = i * ny + j
                    for k in range(start[c], start[c + 1]):
                        if k != p:
                            dx, dy = pts[k, 0] - x, pts[k, 1] - y
                            best = min(best, dx * dx + dy * dy)
            ring += 1
        out[n] = math.sqrt(best)
    return out


@numba.njit(cache=True, nogil=True)
def _slab_extent(pts, start, lo, side, nx, ny, stamp, base, centre, tangent, reach, half):
    """Per station: how many points of the grid lie within ``reach`` of its centre and
    within ``half`` of it along its tangent, and the largest and smallest of their offsets
    across it (the tangent turned a quarter turn anticlockwise). The strip is walked across
    in steps of a cell; ``stamp`` marks the cells a station has looked in (as ``base`` + its
    index) so that no point counts twice."""
    m = centre.shape[0]
    count = np.zeros(m, dtype=np.int64)
    top = np.full(m, -np.inf)
    bottom = np.full(m, np.inf)
    for s in range(m):
        cx, cy, tx, ty, r = centre[s, 0], centre[s, 1], tangent[s, 0], tangent[s, 1], reach[s]
        r2 = r * r
        b = -r
        while True:
            b1 = min(b + side, r)
            x0 = x1 = cx - ty * b
            y0 = y1 = cy + tx * b
            for a in (-half, half):
                for bb in (b, b1):
                    x = cx + tx * a - ty * bb
                    y = cy + ty * a + tx * bb
                    x0, x1, y0, y1 = min(x0, x), max(x1, x), min(y0, y), max(y1, y)
            i0 = max(0, int(np.floor((x0 - lo[0]) / side)))
            i1 = min(nx - 1, int(np.floor((x1 - lo[0]) / side)))
            j0 = max(0, int(np.floor((y0 - lo[1]) / side)))
            j1 = min(ny - 1, int(np.floor((y1 - lo[1]) / side)))
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    c = i * ny + j
                    if stamp[c] == base + s:
                        continue
                    stamp[c] = base + s
                    for k in range(start[c], start[c + 1]):
                        rx, ry = pts[k, 0] - cx, pts[k, 1] - cy
                        if rx * rx + ry * ry > r2 or abs(rx * tx + ry * ty) > half:
                            continue
                        off = ry * tx - rx * ty
                        count[s] += 1
                        top[s] = max(top[s], off)
                        bottom[s] = min(bottom[s], off)
            if b1 >= r:
                break
            b = b1
    return count, top, bottom


@numba.njit(cache=True, nogil=True)
def _first_stop(pts, start, lo, side, nx, ny, index, is_lip, centre, normal, edge, t, bound):
    """Per station, the look of :func:`_unseen`: the first step ``t[k]`` past ``edge`` along
    ``normal`` that has a grid point nearer than ``bound``, and whether the nearest such point
    (the lowest ``index`` of equals) is a lip; k = -1 where no step does."""
    m = centre.shape[0]
    step = np.full(m, -1, dtype=np.int64)
    lip = np.zeros(m, dtype=np.bool_)
    b2 = bound * bound
    for s in range(m):
        for k in range(t.shape[0]):
            x = centre[s, 0] + normal[s, 0] * (edge[s] + t[k])
            y = centre[s, 1] + normal[s, 1] * (edge[s] + t[k])
            gi = int(np.floor((x - lo[0]) / side))
            gj = int(np.floor((y - lo[1]) / side))
            best, who = np.inf, -1
            for i in range(max(0, gi - 1), min(nx, gi + 2)):
                for j in range(max(0, gj - 1), min(ny, gj + 2)):
                    c = i * ny + j
                    for p in range(start[c], start[c + 1]):
                        dx, dy = x - pts[p, 0], y - pts[p, 1]
                        d2 = dx * dx + dy * dy
                        if d2 < b2 and (d2 < best or (d2 == best and index[p] < index[who])):
                            best, who = d2, p
            if who >= 0:
                step[s], lip[s] = k, is_lip[who]
                break
    return step, lip


class _Lips(NamedTuple):
    """What a station looks through for the crack's lips (:mod:`pointcrack3d.measure`, step 4)."""

    grid: _Grid  # the crack's projected points, then those of the points around it
    is_lip: np.ndarray  # per point of the grid (its order): True for the surface's
    spacing: float  # s: the larger of delta and the surface's own point spacing
    reach: float  # farthest past a station's edge that it looks


def _slab_widths(
    grid: _Grid,
    trace: np.ndarray,
    d_path: np.ndarray,
    inner: np.ndarray,
    delta: float,
    step: int,
    cell: float,
    lips: _Lips | None = None,
) -> np.ndarray:
    """Opening width at trace stations: extent of the projected points (those of ``grid``)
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
    centre = np.ascontiguousarray(trace[stations])
    count, top, bottom = _slab_extent(
        *grid.cells(), grid.stamp, grid.visits, centre, tangent, reach, 0.5 * delta
    )
    grid.visits += stations.size
    seen = np.flatnonzero(count)
    if not seen.size:
        return np.full(1, delta)
    top, bottom = top[seen], bottom[seen]
    width = np.where(count[seen] >= 2, top - bottom + cell, delta)
    if lips is None:
        return width
    normal, at = np.column_stack([-tangent[seen, 1], tangent[seen, 0]]), centre[seen]
    unseen = _unseen(lips, at, normal, top) + _unseen(lips, at, -normal, -bottom)
    # An unseen stretch counts where the stations on either side see one too.
    return width + minimum_filter1d(unseen, 2 * UNSEEN_RUN + 1, mode="nearest")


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
    g = lips.grid
    k, lip = _first_stop(
        *g.cells(), g.order, lips.is_lip, centre, np.ascontiguousarray(normal), edge, t, 0.75 * s
    )
    tk = t[np.maximum(k, 0)]
    return np.where((k >= 0) & lip & (tk > 2 * s), tk - s, 0.0)


def _lips(q: np.ndarray, around: Around, shift: np.ndarray, delta: float) -> _Lips:
    """What the width stations look through for the lips: the crack's points and those
    around it that a look can reach (in the crack's box widened by the reach)."""
    reach = around.reach
    lo, hi = q.min(axis=0) - reach - delta, q.max(axis=0) + reach + delta
    xy, surface, rows = around.within(lo, hi)
    is_lip = np.concatenate([np.zeros(len(q), dtype=bool), surface])
    both = np.vstack([q, xy])
    both -= shift
    grid = _Grid(both, 0.75 * delta)
    # The surface's own spacing (from about SPACING_PROBES of its points, those whose hashes
    # are lowest, whatever the points' order): a look must not slip between surface points
    # sparser than delta.
    lips = np.flatnonzero(surface)
    bound = hash_bound(SPACING_PROBES, lips.size)
    if bound is not None:
        lips = lips[around.hashes(rows[lips]) < bound]
    probe = len(q) + lips
    gap = float(np.median(_nearest_other(*grid.cells(), grid.where[probe]))) if probe.size else 0.0
    spacing = max(delta, gap)
    if spacing > delta:
        grid = _Grid(both, 0.75 * spacing)
    return _Lips(grid, is_lip[grid.order], spacing, reach)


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
    around: Around | None = None,
    branches: bool = True,
) -> Traces:
    """The traces and widths of projected points ``q`` (n, 2) (:mod:`pointcrack3d.skeleton`,
    :mod:`pointcrack3d.measure` steps 3–4); ``spacing``: the crack points' own spacing in 3D
    (0: unknown); ``around``: the points around the crack, projected onto its plane on demand,
    and how far to look for a lip (:class:`~pointcrack3d.measure.Around`), or None;
    ``branches``: look for branches."""
    sk = skeleton_2d(q, spacing, branches)
    if sk is None:
        return Traces(np.asarray(q, dtype=np.float64)[:1].copy(), [], 0.0, 0.0, np.zeros(1))
    mask, dist, delta = sk.mask, sk.dist, sk.delta
    lips = None
    if around is not None and len(around) >= 2:
        lips = _lips(sk.tree.data + mask.shift, around, mask.shift, delta)
    step = max(1, int(delta / mask.h))
    grid = _Grid(sk.tree.data, delta)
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
            widths.append(_slab_widths(grid, trace, d_path, inner, delta, step, sk.cell, lips))
        traces.append(trace + mask.shift)
    length = max(0.0, _length(traces[0]) - delta)
    total = length + sum(max(0.0, _length(t) - 0.5 * delta) for t in traces[1:])
    return Traces(traces[0], traces[1:], length, total, np.concatenate(widths))
