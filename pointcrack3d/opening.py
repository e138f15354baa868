"""A crack's opening in its own plane: the mask, the mid-line trace and the widths along it.

Steps 2–4 of :mod:`pointcrack3d.measure` (the method is described there), on a crack's points
projected onto its plane, (n, 2).
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numpy as np
from scipy.ndimage import minimum_filter1d
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

__all__ = ["trace_2d"]

#: Pixels per crack above which the raster is made coarser (bounds time and memory).
MAX_PIXELS = 400_000


#: Projected points closer than this (metres) are merged before measuring.
DEDUPE = 1e-4


#: Trace stations whose neighbourhoods are gathered at once (bounds memory on huge cracks).
STATION_BLOCK = 256


#: Tree queries of at least this many points run on every core (smaller ones are not worth it).
PARALLEL_QUERY = 20_000


#: An unseen stretch counts at a station only where the UNSEEN_RUN stations on either side
#: (about a point spacing apart) see one as well.
UNSEEN_RUN = 4


def _workers(n: int) -> int:
    return -1 if n >= PARALLEL_QUERY else 1


def _smooth(path: np.ndarray, half: int) -> np.ndarray:
    """Moving average over +-half samples, shrinking symmetrically at the ends, (n, 2)."""
    n = path.shape[0]
    if n < 3 or half < 1:
        return path
    i = np.arange(n)
    k = np.minimum(np.minimum(i, n - 1 - i), half)
    s = np.vstack([np.zeros((1, 2)), np.cumsum(path, axis=0)])
    return (s[i + k + 1] - s[i - k]) / (2 * k + 1)[:, None]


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


class _Mask(NamedTuple):
    """Open pixels of side ``h`` of a projected crack: their keys (row * ``width`` + column,
    sorted) and centres (m, 2), in coordinates shifted by ``shift`` from the projections'."""

    keys: np.ndarray
    xy: np.ndarray
    width: int
    h: float
    shift: np.ndarray

    def lookup(self, target: np.ndarray) -> np.ndarray:
        """Index of each key of ``target`` among the open pixels, -1 where it is not open."""
        pos = np.minimum(np.searchsorted(self.keys, target), self.keys.size - 1)
        return np.where(self.keys[pos] == target, pos, -1)

    def centres(self, keys: np.ndarray) -> np.ndarray:
        return _centres(keys, self.width, self.h)


def _centres(keys: np.ndarray, width: int, h: float) -> np.ndarray:
    """Centres (m, 2) of the pixels of side ``h`` with keys row * ``width`` + column."""
    return np.column_stack(((keys // width + 0.5) * h, (keys % width + 0.5) * h))


def _dedupe(q: np.ndarray) -> np.ndarray:
    """``q`` with points that project within :data:`DEDUPE` of each other (deep cracks) once,
    in row order."""
    grid = np.round(q / DEDUPE).astype(np.int64)
    grid -= grid.min(axis=0) if len(grid) else 0
    key = grid[:, 0] * (int(grid[:, 1].max(initial=0)) + 1) + grid[:, 1]
    return q[np.unique(key, return_index=True)[1]]


def _open_mask(q: np.ndarray, h: float, rho: float) -> tuple[_Mask, cKDTree]:
    """Pixels of side ``h`` whose centre lies within ``rho`` of a point of ``q``, and the tree
    of the shifted points (which also gathers the width stations' points)."""
    # Candidate pixels around each point's pixel: only offsets whose centre can come within
    # rho of some point of the home pixel.
    k = int(math.ceil(rho / h)) + 1
    ij = np.floor(q / h).astype(np.int64)
    lo = ij.min(axis=0) - k - 2
    ij -= lo
    width = int(ij[:, 1].max()) + k + 3
    di, dj = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
    gap = np.maximum(np.abs(di) - 0.5, 0.0) ** 2 + np.maximum(np.abs(dj) - 0.5, 0.0) ** 2
    offsets = (di * width + dj)[gap * h * h <= (rho * (1 + 1e-6)) ** 2]
    base = np.unique(ij[:, 0] * width + ij[:, 1])
    cand = np.unique((base[:, None] + offsets[None, :]).ravel())
    shift = lo * h
    centres = _centres(cand, width, h)
    tree = cKDTree(q - shift)
    near = tree.query(centres, distance_upper_bound=rho * (1 + 1e-9), workers=_workers(cand.size))[
        0
    ]
    keep = np.isfinite(near)
    return _Mask(cand[keep], centres[keep], width, h, shift), tree


def _edge_distance(mask: _Mask) -> np.ndarray:
    """Distance of each open pixel's centre to the mask edge: to the nearest closed pixel
    next to an open one, less half a pixel."""
    four = np.array([1, -1, mask.width, -mask.width])
    ring = (mask.keys[:, None] + four[None, :]).ravel()
    ring = np.unique(ring[mask.lookup(ring) < 0])
    return (
        cKDTree(mask.centres(ring)).query(mask.xy, workers=_workers(mask.keys.size))[0]
        - 0.5 * mask.h
    )


def _pixel_graph(mask: _Mask) -> csr_matrix:
    """8-neighbour graph of the open pixels, edges weighted by length, plus a bridge from every
    other component to the largest one (from the pixel nearest to it, the first of equals)."""
    m, h, width = mask.keys.size, mask.h, mask.width
    rows, cols, lens = [], [], []
    for off, length in ((1, h), (width, h), (width + 1, h * math.sqrt(2)), (width - 1, h * 2**0.5)):
        nb = mask.lookup(mask.keys + off)
        ok = nb >= 0
        rows.append(np.flatnonzero(ok))
        cols.append(nb[ok])
        lens.append(np.full(int(ok.sum()), length))
    r, c, ln = np.concatenate(rows), np.concatenate(cols), np.concatenate(lens)
    graph = csr_matrix((ln, (r, c)), shape=(m, m))
    n_comp, comp = connected_components(graph, directed=False)
    if n_comp == 1:
        return graph
    main = np.argmax(np.bincount(comp))
    in_main = np.flatnonzero(comp == main)
    others = np.flatnonzero(comp != main)
    d_o, j_o = cKDTree(mask.xy[in_main]).query(mask.xy[others])
    by = np.lexsort((d_o, comp[others]))
    sel = by[np.r_[True, np.diff(comp[others][by]) != 0]]
    r = np.concatenate([r, others[sel]])
    c = np.concatenate([c, in_main[j_o[sel]]])
    ln = np.concatenate([ln, d_o[sel]])
    return csr_matrix((ln, (r, c)), shape=(m, m))


def _mid_path(graph: csr_matrix, dist: np.ndarray) -> np.ndarray:
    """Pixels of the cheapest path between the ends of the geodesic diameter (two Dijkstra
    sweeps), each edge costing its length / D², D its ends' mean distance to the edge."""
    d0 = dijkstra(graph, directed=False, indices=0)
    a = int(np.argmax(d0))
    b = int(np.argmax(dijkstra(graph, directed=False, indices=a)))
    cost = graph.copy()
    ends = np.repeat(np.arange(graph.shape[0]), np.diff(graph.indptr))
    cost.data = graph.data / (0.5 * (dist[ends] + dist[graph.indices])) ** 2
    _, pred = dijkstra(cost, directed=False, indices=a, return_predecessors=True)
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return np.array(path[::-1])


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


def trace_2d(
    q: np.ndarray,
    spacing: float = 0.0,
    around: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Trace length, widths along the trace (end caps removed) and the trace polyline (m, 2)
    of projected points ``q``; ``spacing``: the crack points' own spacing in 3D (0: unknown);
    ``around``: the projections of the points around the crack, which of them are the
    surface's, and how far to look for a lip (:mod:`pointcrack3d.measure`, step 4), or None."""
    q = _dedupe(q)
    n = q.shape[0]
    if n < 2:
        return 0.0, np.zeros(1), q.copy()
    nn = cKDTree(q).query(q, k=2)[0][:, 1]
    cell = float(np.median(nn))  # what one point stands for across the crack, seen from above
    delta = max(cell, spacing)
    h = min(delta, 0.5 * delta * math.sqrt(max(1.0, 4.0 * n / MAX_PIXELS)))
    mask, tree = _open_mask(q, h, delta)
    dist = _edge_distance(mask)
    path_idx = _mid_path(_pixel_graph(mask), dist)

    d_path = dist[path_idx]
    half = max(1, int(round(max(2 * h, float(np.median(d_path))) / h)))
    trace = _smooth(mask.xy[path_idx], half)
    length = max(0.0, float(np.linalg.norm(np.diff(trace, axis=0), axis=1).sum()) - delta)
    steps = np.linalg.norm(np.diff(mask.xy[path_idx], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    inner = (s >= d_path) & (s[-1] - s >= d_path)
    if not inner.any():
        inner[:] = True
    lips = None
    if around is not None and len(around[0]) >= 2:
        lips = _lips(q, around, mask.shift, delta)
    widths = _slab_widths(tree, trace, d_path, inner, delta, max(1, int(delta / h)), cell, lips)
    return length, widths, trace + mask.shift
