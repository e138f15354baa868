"""Per-crack measurements: size, position, length along the trace, opening width, orientation.

The crack points are taken to be the points inside the crack's opening. For each crack:

1. **Plane.** The local surface plane is fitted by PCA: its normal is the least principal axis
   of the ``surface_xyz`` points within 0.15 m of the crack when given (non-crack points, e.g.
   ``xyz[crack_ids == 0]``; needed for cracks deeper than they are wide), else of the crack's
   own points. The crack points are projected onto the plane, with in-plane axes along the
   crack's principal directions; projections closer than 0.1 mm are merged.
2. **Opening mask.** The projected points are rasterised on a grid of pixels of side h (half the
   point spacing δ, coarser for very large cracks); a pixel is open when its centre lies within
   δ of a point. Gaps wider than 2δ are bridged. δ is the larger of two median nearest-neighbour
   distances: of the crack's points in 3D (the scan's spacing) and of their projections. The
   walls of a deep, narrow crack project into lines whose points lie far closer together than
   the scan's spacing across the crack, but not along it; a δ taken from the projections alone
   would break the mask into pieces.
3. **Trace.** The two ends are the ends of the mask's geodesic diameter (two Dijkstra sweeps).
   The trace is the cheapest path between them where a step costs its length / D², D being the
   distance to the mask edge, so it follows the crack's mid-line; it is then smoothed with a
   moving average about one half-width long. ``length_m`` is the polyline length of the
   smoothed trace, tip to tip, less δ (the mask reaches δ/2 past the crack's tips). On a
   rectangle of width w the trace runs into the corners, so the length is about L + 0.4 w.
4. **Width.** At stations about δ apart along the trace, the opening width is the extent
   across the trace of the points within δ/2 of the station along it (and within 2D + 2δ
   across it, so other parts of the crack are not counted), plus c, the projections' median
   nearest-neighbour distance (each point stands for a cell c wide; c = δ on an open strip,
   far less on steep walls, whose points reach the lips). A station with one point is δ wide;
   one with none is left out, as are stations closer to an end than D (the end caps).
   ``width_mean_m`` and ``width_max_m`` are the mean and max over the stations.
   **Unseen opening.** A scanner looking into a wide crack at a slant sees its far wall but not
   the ground just inside the near lip: there the opening holds no point at all, and the crack
   points span only part of it. So, as the paper measured widths by hand (between the points on
   the opposite edges of the crack), each station also looks past either edge of its points,
   along the line across the trace, for the first point of the surface (``surface_xyz``) or of
   another crack, up to ``min(lip_reach, half the crack's extent)`` away (LIP_REACH, 0.2 m,
   by default). When that point is on the surface, more than 2 s past the edge (s: the larger
   of δ and the surface's own point spacing), the stretch less s is unseen opening and is
   added to the station's width, but only where the UNSEEN_RUN stations on either side see an
   unseen stretch too (the least of them is added): a lone gap between surface points is not
   an opening. Without ``surface_xyz``, or with ``lip_reach`` 0, widths are those of the
   crack points alone.
5. **Orientation** of the trace's first principal axis, taken pointing downwards (z is up):
   ``plunge_deg`` = angle below the horizontal, 0–90; ``trend_deg`` = azimuth of its horizontal
   part, clockwise from north (+y), 0–360 (0–180 for an exactly horizontal trace, 0 for a
   vertical one).

``mean_prob`` is the mean crack probability of the crack's points (NaN without ``probs``).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.ndimage import minimum_filter1d
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from pointcrack3d.errors import BadInputError, OutputExistsError
from pointcrack3d.io.atomic import atomic_path, write_csv

__all__ = ["CrackMeasure", "measure_cracks", "write_crack_table"]

#: Radius in metres of the surface neighbourhood used for the plane when ``surface_xyz`` is given.
SURFACE_RADIUS = 0.15
#: At most this many surface points (a seeded random subset) are used for the planes.
MAX_SURFACE = 200_000
#: Crack points (evenly spaced in input order) whose surface neighbourhoods make the plane.
PLANE_PROBES = 64
#: Pixels per crack above which the raster is made coarser (bounds time and memory).
MAX_PIXELS = 400_000
#: Projected points closer than this (metres) are merged before measuring.
DEDUPE = 1e-4
#: Trace stations whose neighbourhoods are gathered at once (bounds memory on huge cracks).
STATION_BLOCK = 256
#: Tree queries of at least this many points run on every core (smaller ones are not worth it).
PARALLEL_QUERY = 20_000
#: Farthest in metres past the crack points' edge that a station looks for the opposite lip.
LIP_REACH = 0.2
#: Default radius of :func:`surface_near`: every surface point within LIP_REACH of a crack
#: point across the trace and LIP_REACH off its plane is within it.
SURFACE_REACH = 0.3
#: An unseen stretch counts at a station only where the UNSEEN_RUN stations on either side
#: (about a point spacing apart) see one as well.
UNSEEN_RUN = 4
#: Side in metres of the cells that gather the points around a crack for its lips.
LIP_CELL = 0.05


def _workers(n: int) -> int:
    return -1 if n >= PARALLEL_QUERY else 1


@dataclass(frozen=True)
class CrackMeasure:
    """One row of the crack table; lengths in metres.

    Attributes:
        id: Crack id (1..K).
        n_points: Points in the crack.
        centroid_x: Mean x of the crack's points (likewise y, z).
        length_m: Length along the trace, tip to tip.
        width_mean_m: Mean opening width across the trace.
        width_max_m: Largest opening width across the trace.
        trend_deg: Azimuth of the trace, clockwise from north (+y), 0–360.
        plunge_deg: Angle of the trace below the horizontal, 0–90.
        mean_prob: Mean crack probability of its points (NaN when unknown).
    """

    id: int
    n_points: int
    centroid_x: float
    centroid_y: float
    centroid_z: float
    length_m: float
    width_mean_m: float
    width_max_m: float
    trend_deg: float
    plunge_deg: float
    mean_prob: float


def _pca_axes(pts: np.ndarray) -> np.ndarray:
    """Principal axes of (n, 3) points as columns, largest variance first."""
    centred = pts - pts.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    return vecs[:, ::-1]


def _trend_plunge(direction: np.ndarray) -> tuple[float, float]:
    d = direction / np.linalg.norm(direction)
    horizontal = math.hypot(d[0], d[1])
    if d[2] > 0 or (abs(d[2]) < 1e-12 and (d[0] < 0 or (d[0] == 0 and d[1] < 0))):
        d = -d
    plunge = math.degrees(math.atan2(-d[2], horizontal))
    if horizontal < 1e-12:
        return 0.0, 90.0
    trend = math.degrees(math.atan2(d[0], d[1])) % 360.0
    return trend, max(0.0, plunge)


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
    """What a station looks through for the crack's lips (module docstring, step 4)."""

    tree: cKDTree  # the crack's projected points, then those of the points around it
    is_lip: np.ndarray  # per point of the tree: True for the surface's, False for a crack's
    spacing: float  # s: the larger of delta and the surface's own point spacing
    reach: float  # farthest past a station's edge that it looks


def _trace_2d(
    q: np.ndarray,
    spacing: float = 0.0,
    around: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Trace length, widths along the trace (end caps removed) and the trace polyline (m, 2)
    of projected points ``q``; ``spacing``: the crack points' own spacing in 3D (0: unknown);
    ``around``: the projections of the points around the crack, which of them are the
    surface's, and how far to look for a lip (module docstring, step 4), or None."""
    # Points that project within 0.1 mm of each other (deep cracks) count once.
    grid = np.round(q / DEDUPE).astype(np.int64)
    grid -= grid.min(axis=0) if len(grid) else 0
    key = grid[:, 0] * (int(grid[:, 1].max(initial=0)) + 1) + grid[:, 1]  # row order kept
    q = q[np.unique(key, return_index=True)[1]]
    n = q.shape[0]
    if n < 2:
        return 0.0, np.zeros(1), q.copy()
    nn = cKDTree(q).query(q, k=2)[0][:, 1]
    cell = float(np.median(nn))  # what one point stands for across the crack, seen from above
    delta = max(cell, spacing)
    h = min(delta, 0.5 * delta * math.sqrt(max(1.0, 4.0 * n / MAX_PIXELS)))
    rho = delta

    # Candidate pixels around each point's pixel, kept when their centre is within rho of a
    # point. Only offsets whose centre can come within rho of some point of the home pixel.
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
    centres = np.column_stack(((cand // width + 0.5) * h, (cand % width + 0.5) * h))
    shift = lo * h
    tree = cKDTree(q - shift)  # also gathers the width stations' points
    bound = rho * (1 + 1e-9)
    near = tree.query(centres, distance_upper_bound=bound, workers=_workers(cand.size))[0]
    keep = np.isfinite(near)
    keys = cand[keep]  # sorted
    xy = centres[keep]
    m = keys.size

    def lookup(target: np.ndarray) -> np.ndarray:
        pos = np.minimum(np.searchsorted(keys, target), m - 1)
        return np.where(keys[pos] == target, pos, -1)

    # Distance to the mask edge: to the nearest closed pixel next to an open one.
    four = np.array([1, -1, width, -width])
    ring = (keys[:, None] + four[None, :]).ravel()
    ring = np.unique(ring[lookup(ring) < 0])
    ring_xy = np.column_stack(((ring // width + 0.5) * h, (ring % width + 0.5) * h))
    dist = cKDTree(ring_xy).query(xy, workers=_workers(m))[0] - 0.5 * h

    # 8-neighbour grid graph, plus bridges from every other component to the largest one.
    rows, cols, lens = [], [], []
    for off, length in ((1, h), (width, h), (width + 1, h * math.sqrt(2)), (width - 1, h * 2**0.5)):
        nb = lookup(keys + off)
        ok = nb >= 0
        rows.append(np.flatnonzero(ok))
        cols.append(nb[ok])
        lens.append(np.full(int(ok.sum()), length))
    r, c, ln = np.concatenate(rows), np.concatenate(cols), np.concatenate(lens)
    graph = csr_matrix((ln, (r, c)), shape=(m, m))
    n_comp, comp = connected_components(graph, directed=False)
    if n_comp > 1:
        main = np.argmax(np.bincount(comp))
        in_main = np.flatnonzero(comp == main)
        others = np.flatnonzero(comp != main)
        d_o, j_o = cKDTree(xy[in_main]).query(xy[others])
        # Per other component, its pixel nearest to the largest one (the first of equals).
        by = np.lexsort((d_o, comp[others]))
        sel = by[np.r_[True, np.diff(comp[others][by]) != 0]]
        r = np.concatenate([r, others[sel]])
        c = np.concatenate([c, in_main[j_o[sel]]])
        ln = np.concatenate([ln, d_o[sel]])
        graph = csr_matrix((ln, (r, c)), shape=(m, m))
    d0 = dijkstra(graph, directed=False, indices=0)
    a = int(np.argmax(d0))
    da = dijkstra(graph, directed=False, indices=a)
    b = int(np.argmax(da))
    # The same edges, each costing its length / D^2 (D: mean distance to the edge at its ends).
    cost = graph.copy()
    ends = np.repeat(np.arange(m), np.diff(graph.indptr))
    cost.data = graph.data / (0.5 * (dist[ends] + dist[graph.indices])) ** 2
    _, pred = dijkstra(cost, directed=False, indices=a, return_predecessors=True)
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    path_idx = np.array(path[::-1])

    d_path = dist[path_idx]
    half = max(1, int(round(max(2 * h, float(np.median(d_path))) / h)))
    trace = _smooth(xy[path_idx], half)
    seg = np.linalg.norm(np.diff(trace, axis=0), axis=1)
    length = max(0.0, float(seg.sum()) - delta)

    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy[path_idx], axis=0), axis=1))])
    inner = (s >= d_path) & (s[-1] - s >= d_path)
    if not inner.any():
        inner[:] = True
    lips = None
    if around is not None and len(around[0]) >= 2:
        xy, surface, reach = around
        # Only the points a station's look can reach: in the crack's box widened by the reach.
        box = np.all((xy >= q.min(axis=0) - reach - delta)
                     & (xy <= q.max(axis=0) + reach + delta), axis=1)  # fmt: skip
        is_lip = np.concatenate([np.zeros(len(q), dtype=bool), surface[box]])
        both = cKDTree(np.vstack([q, xy[box]]) - shift)
        # The surface's own spacing (from up to 2000 of its points): a look must not slip
        # between surface points sparser than delta.
        probe = np.flatnonzero(is_lip)[:: max(1, int(is_lip.sum()) // 2000)]
        gap = float(np.median(both.query(both.data[probe], k=2)[0][:, 1])) if probe.size else 0.0
        lips = _Lips(both, is_lip, max(delta, gap), reach)
    widths = _slab_widths(tree, trace, d_path, inner, delta, max(1, int(delta / h)), cell, lips)
    return length, widths, trace + shift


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
    left out), plus the unseen opening past its edges when ``lips`` are given (module
    docstring, step 4).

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


class _Cells:
    """Points binned in cubic cells of side ``side``, to gather those near a crack at once."""

    def __init__(self, pts: np.ndarray, side: float, pad: int) -> None:
        self.side, self.pad = side, pad
        self.origin = pts.min(axis=0) - (pad + 1) * side
        ijk = np.floor((pts - self.origin) / side).astype(np.int64)
        self.span = ijk.max(axis=0) + pad + 2
        keys = self._key(ijk)
        self.order = np.argsort(keys, kind="stable")
        self.keys = keys[self.order]

    def _key(self, ijk: np.ndarray) -> np.ndarray:
        return (ijk[..., 0] * self.span[1] + ijk[..., 1]) * self.span[2] + ijk[..., 2]

    def near(self, pts: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the points in cells within ``radius`` of a point of ``pts`` along every
        axis (a superset of those within ``radius``), each once, in increasing order."""
        k = min(self.pad, int(math.ceil(radius / self.side)))
        ijk = np.floor((pts - self.origin) / self.side).astype(np.int64)
        ijk = np.clip(ijk, k, self.span - k - 1)
        home = np.unique(self._key(ijk))
        d = np.arange(-k, k + 1)
        offsets = ((d[:, None, None] * self.span[1] + d[None, :, None]) * self.span[2]) + d
        cells = np.unique((home[:, None] + offsets.ravel()[None, :]).ravel())
        lo = np.searchsorted(self.keys, cells, side="left")
        n = np.searchsorted(self.keys, cells, side="right") - lo
        lo, n = lo[n > 0], n[n > 0]
        if not n.size:
            return np.zeros(0, np.int64)
        at = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n) + np.arange(n.sum())
        return np.sort(self.order[at])


def measure_cracks(
    xyz: np.ndarray,
    crack_ids: np.ndarray,
    probs: np.ndarray | None = None,
    surface_xyz: np.ndarray | None = None,
    lip_reach: float = LIP_REACH,
) -> list[CrackMeasure]:
    """Measure every crack: point count, centroid, length, widths, orientation, mean prob.

    See the module docstring for the method and conventions.

    Args:
        xyz: Coordinates, (N, 3), float64.
        crack_ids: Crack id per point, (N,); 0 = no crack.
        probs: Crack probability per point, (N,), or None.
        surface_xyz: Non-crack surface points, (S, 3), for the local plane and the lips, or
            None. For the lips it must hold every surface point within ``lip_reach * sqrt(2)``
            of a crack point (as :func:`surface_near` with its default radius does for the
            default ``lip_reach``).
        lip_reach: Farthest in metres past the crack points' edge that a width station looks
            for a lip (module docstring, step 4); 0 = widths of the crack points alone.

    Returns:
        One :class:`CrackMeasure` per crack id, in increasing id order.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise BadInputError(None, f"xyz must have shape (N, 3), got {xyz.shape}")
    crack_ids = np.asarray(crack_ids)
    if crack_ids.shape != (xyz.shape[0],):
        raise BadInputError(
            None, f"crack_ids must have shape ({xyz.shape[0]},), got {crack_ids.shape}"
        )
    if probs is not None:
        probs = np.asarray(probs, dtype=np.float64)
        if probs.shape != (xyz.shape[0],):
            raise BadInputError(None, f"probs must have shape ({xyz.shape[0]},), got {probs.shape}")
    if not (math.isfinite(lip_reach) and lip_reach >= 0):
        raise BadInputError(None, f"lip_reach must be >= 0 metres, got {lip_reach!r}")
    tree = lip_cells = None
    if surface_xyz is not None:
        surface_xyz = np.asarray(surface_xyz, dtype=np.float64)
        if surface_xyz.ndim != 2 or surface_xyz.shape[1] != 3:
            raise BadInputError(
                None, f"surface_xyz must have shape (S, 3), got {surface_xyz.shape}"
            )
        if surface_xyz.shape[0] and lip_reach > 0:
            # Other cracks' points block a station's look for a lip as the surface does, but
            # are no lip: lip_id holds 0 for the surface, the crack id for the others.
            cracked = np.flatnonzero(crack_ids != 0)
            lip_xyz = np.vstack([surface_xyz, xyz[cracked]])
            lip_pad = int(math.ceil(lip_reach * math.sqrt(2.0) / LIP_CELL))
            lip_cells = _Cells(lip_xyz, LIP_CELL, lip_pad)
            lip_id = np.concatenate([np.zeros(len(surface_xyz), np.int64), crack_ids[cracked]])
        if surface_xyz.shape[0] > MAX_SURFACE:  # a plane needs hundreds of points, not millions
            keep = np.random.default_rng(0).choice(len(surface_xyz), MAX_SURFACE, replace=False)
            surface_xyz = surface_xyz[np.sort(keep)]
        if surface_xyz.shape[0] >= 3:
            origin = surface_xyz.mean(axis=0)
            tree = cKDTree(surface_xyz - origin)
            in_reach = np.zeros(len(surface_xyz), dtype=bool)

    order = np.argsort(crack_ids, kind="stable")
    sorted_ids = crack_ids[order]
    ids, starts = np.unique(sorted_ids, return_index=True)
    ends = np.append(starts[1:], sorted_ids.size)
    rows: list[CrackMeasure] = []
    for cid, s0, s1 in zip(ids, starts, ends, strict=True):
        if cid == 0:
            continue
        idx = order[s0:s1]
        pts = xyz[idx]
        centroid = pts[0] + (pts - pts[0]).mean(axis=0)
        local = pts - centroid
        axes = _pca_axes(local) if len(local) >= 3 else np.eye(3)
        normal = axes[:, 2]
        if tree is not None:
            probe = local[:: max(1, len(local) // PLANE_PROBES)] + (centroid - origin)
            in_reach[:] = False
            for hits in tree.query_ball_point(probe, SURFACE_RADIUS):
                in_reach[hits] = True
            near = np.flatnonzero(in_reach)
            if near.size >= 3:
                normal = _pca_axes(tree.data[near.astype(np.int64)])[:, 2]
        # In-plane axes: the crack's principal directions after projection onto the plane.
        flat = local - np.outer(local @ normal, normal)
        in_plane = _pca_axes(flat)[:, :2] if len(flat) >= 3 else axes[:, :2]
        q = flat @ in_plane
        spacing = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1])) if len(pts) >= 2 else 0.0
        around = None
        if lip_cells is not None:
            # No opening is taken to be wider than half the crack's extent.
            reach = min(lip_reach, 0.5 * float(np.ptp(q[:, 0])))
            near = lip_cells.near(pts, reach * math.sqrt(2.0))
            near = near[lip_id[near] != cid]
            rel = lip_xyz[near] - centroid
            around = ((rel - np.outer(rel @ normal, normal)) @ in_plane, lip_id[near] == 0, reach)
        length, widths, trace = _trace_2d(q, spacing, around)
        trace3 = trace @ in_plane.T
        direction = _pca_axes(trace3)[:, 0] if len(trace3) >= 2 else in_plane[:, 0]
        trend, plunge = _trend_plunge(direction)
        rows.append(
            CrackMeasure(
                id=int(cid),
                n_points=int(idx.size),
                centroid_x=float(centroid[0]),
                centroid_y=float(centroid[1]),
                centroid_z=float(centroid[2]),
                length_m=float(length),
                width_mean_m=float(widths.mean()),
                width_max_m=float(widths.max()),
                trend_deg=float(trend),
                plunge_deg=float(plunge),
                mean_prob=float(probs[idx].mean()) if probs is not None else math.nan,
            )
        )
    return rows


def write_crack_table(
    rows: Sequence[CrackMeasure],
    csv_path: str | Path,
    json_path: str | Path,
    *,
    overwrite: bool = False,
) -> None:
    """Write the crack table as CSV and JSON, atomically.

    CSV columns follow :class:`CrackMeasure`'s fields; NaN is written as ``nan`` in CSV and
    ``null`` in JSON. An empty list gives a header-only CSV and ``[]``. Both targets are
    checked before either is written.

    Raises:
        OutputExistsError: A target exists and ``overwrite`` is False.
    """
    names = [f.name for f in dataclasses.fields(CrackMeasure)]
    if not overwrite:
        for p in (csv_path, json_path):
            if Path(p).exists():
                raise OutputExistsError(p)
    cells = ([repr(getattr(row, k)) for k in names] for row in rows)
    write_csv(csv_path, names, cells, overwrite=overwrite)
    records = []
    for row in rows:
        rec = dataclasses.asdict(row)
        finite = {k: v for k, v in rec.items() if not isinstance(v, float) or math.isfinite(v)}
        records.append({k: finite.get(k) for k in rec})
    with atomic_path(json_path, overwrite=overwrite) as tmp:
        Path(tmp).write_text(json.dumps(records, indent=2) + "\n")


def surface_near(
    xyz: np.ndarray, crack_mask: np.ndarray, radius: float = SURFACE_REACH
) -> np.ndarray:
    """Non-crack points in the grid cell of a crack point or in one of its 26 neighbours.

    The cells have side ``radius`` and a corner at the crack points' lowest corner.

    A cheap superset of the surface within ``radius`` of any crack, to pass as
    ``surface_xyz`` to :func:`measure_cracks` without building a tree over a whole scan.

    Returns:
        (S, 3) float64 coordinates.
    """
    crack_mask = np.asarray(crack_mask, dtype=bool)
    if not crack_mask.any():
        return np.zeros((0, 3))
    origin = xyz[crack_mask].min(axis=0) - 2 * radius
    cells = np.floor((xyz - origin) / radius).astype(np.int64)
    span = cells.max(axis=0) + 2
    np.maximum(cells, -1, out=cells)

    def key(c: np.ndarray) -> np.ndarray:
        c = np.clip(c + 1, 0, span)
        return (c[:, 0] * (span[1] + 1) + c[:, 1]) * (span[2] + 1) + c[:, 2]

    # Crack cells lie at least one cell inside the clipped range, so their neighbours' keys are
    # their own plus a fixed offset.
    crack_keys = np.unique(key(cells[crack_mask]))
    d = np.arange(-1, 2)
    offsets = ((d[:, None, None] * (span[1] + 1) + d[None, :, None]) * (span[2] + 1)) + d
    dilated = np.unique((crack_keys[:, None] + offsets.ravel()[None]).ravel())
    surface = ~crack_mask
    near = np.zeros(len(xyz), dtype=bool)
    near[surface] = np.isin(key(cells[surface]), dilated)
    return xyz[near]
