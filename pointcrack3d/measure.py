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

The crack points are taken in an order of their own (:func:`point_order`), the surface points
that the planes and the surface's spacing use are chosen by a hash of their coordinates, and
the lips are minima over the surface points: the rows depend on the points, not on the order
they come in.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from pathlib import Path

import numba
import numpy as np
from scipy.ndimage import maximum_filter1d
from scipy.spatial import cKDTree

from pointcrack3d.bounds import bounds
from pointcrack3d.errors import BadInputError, OutputExistsError
from pointcrack3d.io.atomic import atomic_path, write_csv
from pointcrack3d.linkage import _check_xyz, _cores
from pointcrack3d.opening import trace_2d
from pointcrack3d.sampling import coordinate_hashes, hash_bound
from pointcrack3d.skeleton import pca_axes, simplify

__all__ = ["CrackMeasure", "measure_cracks", "write_crack_table"]

#: Radius in metres of the surface neighbourhood used for the plane when ``surface_xyz`` is given.
SURFACE_RADIUS = 0.15


#: About this many surface points (a pseudo-random subset: those whose coordinates' hash lies
#: below a bound) are used for the planes when there are more.
MAX_SURFACE = 200_000


#: Crack points (evenly spaced in :func:`point_order`) whose surface neighbourhoods make the
#: plane.
PLANE_PROBES = 64


#: Farthest in metres past the crack points' edge that a station looks for the opposite lip.
LIP_REACH = 0.2


#: Default radius of :func:`surface_near`: every surface point within LIP_REACH of a crack
#: point across the trace and LIP_REACH off its plane is within it.
SURFACE_REACH = 0.3


#: Side in metres of the cells by which the crack points are put in order (:func:`point_order`).
ORDER_CELL = 0.05


#: Crack points whose median height off the plane gives a trace vertex's.
LIFT_NEIGHBOURS = 8
#: Trace vertices are kept where the trace departs by more than this share of the crack points'
#: spacing from a straight line between the vertices kept (Douglas-Peucker): the GeoJSON and
#: DXF hold a few vertices per centimetre, not one per raster pixel.
TRACE_TOLERANCE = 0.25
#: Cells of a box up to which cells are dilated (:func:`_dilated_keys`) and looked up
#: (:class:`SurfaceCells`) in a box of a bool each.
DENSE_CELLS = 1 << 26
#: Points are ordered by cell with a counting sort (an integer per cell of their box) where
#: the box has at most this many cells per point, else by argsort.
COUNTING_CELLS_PER_POINT = 8
#: Side in metres of the cells that gather the points around a crack for its lips.
LIP_CELL = 0.05


@dataclass(frozen=True)
class CrackMeasure:
    """One row of the crack table; lengths in metres.

    Attributes:
        id: Crack id (1..K).
        n_points: Points in the crack.
        centroid_x: Mean x of the crack's points (likewise y, z).
        length_m: Length along the main trace, tip to tip.
        total_length_m: Length of the main trace and its branches.
        n_branches: Branches of the main trace.
        width_mean_m: Mean opening width across the traces.
        width_max_m: Largest opening width across the traces.
        trend_deg: Azimuth of the trace, clockwise from north (+y), 0–360.
        plunge_deg: Angle of the trace below the horizontal, 0–90.
        mean_prob: Mean crack probability of its points (NaN when unknown).
        traces: The main trace, then each branch, in the scan's coordinates, (m, 3) each; not
            a column of the table.
    """

    id: int
    n_points: int
    centroid_x: float
    centroid_y: float
    centroid_z: float
    length_m: float
    total_length_m: float
    n_branches: int
    width_mean_m: float
    width_max_m: float
    trend_deg: float
    plunge_deg: float
    mean_prob: float
    traces: tuple[np.ndarray, ...] = field(default=(), repr=False, compare=False)


#: The crack table's columns: every field of :class:`CrackMeasure` but its traces.
TABLE_COLUMNS = tuple(f.name for f in fields(CrackMeasure) if f.name != "traces")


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


def _dilated_keys(ijk: np.ndarray, k: int, key) -> np.ndarray:
    """Sorted keys (``key``: (M, 3) cell indices -> keys, linear in them and ascending in
    row-major order) of the cells within ``k`` cells along every axis of cells ``ijk``: in a
    box of bools dilated axis by axis where the box is small, else every cell's offsets
    gathered."""
    lo, hi = ijk.min(axis=0) - k, ijk.max(axis=0) + k
    shape = tuple(int(v) for v in hi - lo + 1)
    if math.prod(shape) > DENSE_CELLS:
        d = np.arange(-k, k + 1)
        step = np.stack(np.meshgrid(d, d, d, indexing="ij"), axis=-1).reshape(-1, 3)
        offsets = key(step) - key(np.zeros((1, 3), np.int64))
        home = np.unique(key(ijk))
        return np.unique((home[:, None] + offsets[None, :]).ravel())
    box = np.zeros(shape, dtype=bool)
    box[tuple((ijk - lo).T)] = True
    for axis in range(3):
        box = maximum_filter1d(box, 2 * k + 1, axis=axis, mode="constant")
    return key(np.argwhere(box) + lo)  # row-major: ascending keys


class _Cells:
    """Points binned in cubic cells of side ``side``, to gather those near a crack at once."""

    def __init__(
        self, pts: np.ndarray, side: float, pad: int, low: np.ndarray | None = None
    ) -> None:
        self.side, self.pad = side, pad
        # ``low``: the lowest corner of the whole set when ``pts`` is a part of it, so that a
        # part's cells are the whole set's
        lowest, highest = bounds(pts)
        self.origin = (lowest if low is None else low) - (pad + 1) * side
        # floor((x - origin) / side) rises with x, so the highest cell is the highest point's
        top = np.floor((highest - self.origin) / side).astype(np.int64)
        self.span = top + pad + 2
        keys = _cell_keys(pts, self.origin, float(side), self.span)
        n_cells = math.prod(int(v) for v in self.span)
        if n_cells <= min(DENSE_CELLS, COUNTING_CELLS_PER_POINT * len(pts)):
            # a counting sort: the stable argsort's order (and the keys in it) in O(N)
            self.order, self.keys = _counting_order(keys, n_cells)
        else:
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
        cells = _dilated_keys(ijk, k, self._key)
        lo = np.searchsorted(self.keys, cells, side="left")
        n = np.searchsorted(self.keys, cells, side="right") - lo
        lo, n = lo[n > 0], n[n > 0]
        if not n.size:
            return np.zeros(0, np.int64)
        at = np.repeat(lo - np.concatenate([[0], np.cumsum(n)[:-1]]), n) + np.arange(n.sum())
        return np.sort(self.order[at])


@numba.njit(cache=True, nogil=True)
def _cell_keys(pts, origin, side, span):  # pragma: no cover - compiled
    """Each point's :meth:`_Cells._key` of its cell of side ``side`` from ``origin``."""
    keys = np.empty(pts.shape[0], dtype=np.int64)
    for i in range(pts.shape[0]):
        key = 0
        for a in range(3):
            key = key * span[a] + np.int64(np.floor((pts[i, a] - origin[a]) / side))
        keys[i] = key
    return keys


@numba.njit(cache=True, nogil=True)
def _counting_order(keys, n_keys):  # pragma: no cover - compiled
    """The positions of ``keys`` (each in [0, ``n_keys``)) in ascending order, equal keys in
    their order (``np.argsort(keys, kind="stable")``), and the keys in that order (written
    run by run, not gathered)."""
    start = np.zeros(n_keys + 1, dtype=np.int64)
    for k in keys:
        start[k + 1] += 1
    for k in range(n_keys):
        start[k + 1] += start[k]
    ordered = np.empty(keys.size, dtype=keys.dtype)
    for k in range(n_keys):
        ordered[start[k] : start[k + 1]] = k
    order = np.empty(keys.size, dtype=np.int64)
    for i in range(keys.size):
        order[start[keys[i]]] = i
        start[keys[i]] += 1
    return order, ordered


class _Surroundings:
    """The surface points around the cracks: a tree of (about :data:`MAX_SURFACE` of) them for
    the planes, and cells of the surface and crack points for the lips (module docstring)."""

    def __init__(self, lip_reach: float) -> None:
        """Empty: :meth:`set_lips` and :meth:`set_planes` fill it (or :meth:`of`)."""
        self.lip_reach = lip_reach
        self.cells = self.tree = None

    @classmethod
    def of(
        cls, xyz: np.ndarray, crack_ids: np.ndarray, surface_xyz: np.ndarray, lip_reach: float
    ) -> _Surroundings:
        """The surroundings of every crack of a whole scan, of its crack points ``xyz`` (their
        ``crack_ids`` none 0) and its surface."""
        env = cls(lip_reach)
        env.set_lips(surface_xyz, xyz, crack_ids)
        env.set_planes(plane_points(surface_xyz, coordinate_hashes(surface_xyz)))
        return env

    def set_lips(
        self,
        surface_xyz: np.ndarray,
        crack_xyz: np.ndarray,
        crack_ids: np.ndarray,
        low: np.ndarray | None = None,
        any_surface: bool | None = None,
    ) -> None:
        """The cells for the lips: of ``surface_xyz`` (in any order: the lips are the nearest
        points, ties going to the crack's own points, which come first in a look-up, then the
        surface's, then the other cracks') and the crack points (in :func:`point_order`);
        ``low`` and ``any_surface`` of the whole scan when these are the part around a crack."""
        self.cells = None
        any_surface = surface_xyz.shape[0] > 0 if any_surface is None else any_surface
        if any_surface and self.lip_reach > 0:
            # Other cracks' points block a station's look for a lip as the surface does, but
            # are no lip: lip_id holds 0 for the surface, the crack id for the others.
            self.lip_xyz = np.vstack([surface_xyz, crack_xyz])
            pad = int(math.ceil(self.lip_reach * math.sqrt(2.0) / LIP_CELL))
            self.cells = _Cells(self.lip_xyz, LIP_CELL, pad, low)
            # zeros, then the crack ids: the surface's part is never written (no concatenation)
            self.lip_id = np.zeros(len(surface_xyz) + len(crack_ids), np.int64)
            self.lip_id[len(surface_xyz) :] = crack_ids

    def set_planes(self, plane_xyz: np.ndarray) -> None:
        """The tree for the planes, of :func:`plane_points` (in the order of their hashes)."""
        self.tree = None
        if plane_xyz.shape[0] >= 3:
            self.origin = plane_xyz.mean(axis=0)
            self.tree = cKDTree(plane_xyz - self.origin)

    def normal(self, local: np.ndarray, centroid: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """Normal of the surface within :data:`SURFACE_RADIUS` of the crack's points ``local``
        (relative to ``centroid``), ``fallback`` when fewer than 3 surface points are."""
        if self.tree is None:
            return fallback
        probe = local[:: max(1, len(local) // PLANE_PROBES)] + (centroid - self.origin)
        in_reach = np.zeros(self.tree.n, dtype=bool)
        for hits in self.tree.query_ball_point(probe, SURFACE_RADIUS):
            in_reach[hits] = True
        near = np.flatnonzero(in_reach)
        if near.size < 3:
            return fallback
        return pca_axes(self.tree.data[near.astype(np.int64)])[:, 2]

    def around(self, cid: int, pts: np.ndarray, q: np.ndarray, frame: tuple) -> Around | None:
        """The points around crack ``cid`` (points ``pts``, projected ``q``; ``frame``:
        centroid, normal, in-plane axes) that its lips are looked for among; None without
        cells."""
        if self.cells is None:
            return None
        # No opening is taken to be wider than half the crack's extent.
        reach = min(self.lip_reach, 0.5 * float(np.ptp(q[:, 0])))
        near = self.cells.near(pts, reach * math.sqrt(2.0))
        return Around(self, cid, near, frame, reach)


class Around:
    """The lips' candidates of one crack: the points of :class:`_Surroundings` in cells near
    it but the crack's own (``len``: how many), projected onto its plane on demand within a
    box of the plane (:meth:`within`), and how far past its edge a station looks (``reach``)."""

    #: Metres by which the box of :meth:`within` is widened for the compiled pass that picks
    #: the points to project (far above its rounding), so that none the exact projections
    #: put in the box is left out.
    MARGIN = 1e-6

    def __init__(self, env: _Surroundings, cid: int, near: np.ndarray, frame: tuple, reach):
        self.env, self.cid, self.near, self.frame, self.reach = env, cid, near, frame, reach
        self.n = int(np.count_nonzero(env.lip_id[near] != cid))

    def __len__(self) -> int:
        return self.n

    def within(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Projections (m, 2) of the candidates whose projections lie in [``lo``, ``hi``],
        which of them are the surface's, and their rows (for :meth:`hashes`)."""
        env, (centroid, normal, in_plane) = self.env, self.frame
        keep = self.near[_in_plane_box(env.lip_xyz, env.lip_id, self.near, self.cid, centroid,
                                       np.ascontiguousarray(in_plane), lo - self.MARGIN,
                                       hi + self.MARGIN)]  # fmt: skip
        rel = env.lip_xyz[keep] - centroid
        xy = (rel - np.outer(rel @ normal, normal)) @ in_plane
        x, y = xy[:, 0], xy[:, 1]
        inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
        keep = keep[inside]
        return xy[inside], env.lip_id[keep] == 0, keep

    def hashes(self, rows: np.ndarray) -> np.ndarray:
        """:func:`coordinate_hashes` of the candidates at ``rows`` (of :meth:`within`)."""
        return coordinate_hashes(self.env.lip_xyz, rows)


@numba.njit(cache=True, nogil=True)
def _in_plane_box(xyz, ids, near, cid, centroid, in_plane, lo, hi):  # pragma: no cover
    """(len(near),) bool: point ``near[k]`` is not of crack ``cid`` and its coordinates
    along the two ``in_plane`` axes (relative to ``centroid``) lie in [``lo``, ``hi``]."""
    out = np.zeros(near.shape[0], dtype=np.bool_)
    for k in range(near.shape[0]):
        p = near[k]
        if ids[p] == cid:
            continue
        inside = True
        for a in range(2):
            v = 0.0
            for d in range(3):
                v += (xyz[p, d] - centroid[d]) * in_plane[d, a]
            if v < lo[a] or v > hi[a]:
                inside = False
        out[k] = inside
    return out


class _Lift:
    """Trace vertices in the crack's plane back into the scan's coordinates, each at the
    median height off the plane of the crack points nearest to it there: through the middle
    of the opening."""

    def __init__(self, q, height, centroid, normal, in_plane) -> None:
        self.tree, self.height = cKDTree(q), height
        self.centroid, self.normal, self.in_plane = centroid, normal, in_plane

    def __call__(self, trace: np.ndarray) -> np.ndarray:
        k = min(LIFT_NEIGHBOURS, self.tree.n)
        nearest = self.tree.query(trace, k=k)[1].reshape(len(trace), k)
        up = np.median(self.height[nearest], axis=1)
        return self.centroid + trace @ self.in_plane.T + np.outer(up, self.normal)


def point_order(xyz: np.ndarray) -> np.ndarray:
    """An order of the points ``xyz`` (n, 3) that depends on the points alone, not on the
    order they come in: by cells of :data:`ORDER_CELL` metres (x, then y, then z; nearby
    points stay near each other, which the trees and grids of the measurement want) and
    within a cell by the points' hashes (:func:`coordinate_hashes`; equal points in their
    order)."""
    if not len(xyz):
        return np.zeros(0, np.int64)
    cell = np.floor((xyz - bounds(xyz)[0]) / ORDER_CELL).astype(np.int64)
    return np.lexsort((coordinate_hashes(xyz), cell[:, 2], cell[:, 1], cell[:, 0]))


def crack_points(xyz: np.ndarray, crack_ids: np.ndarray) -> np.ndarray:
    """Indices of the points of any crack (``crack_ids`` not 0), in :func:`point_order`: the
    order the cracks are measured in."""
    cracked = np.flatnonzero(crack_ids != 0)
    return cracked[point_order(xyz[cracked])]


def plane_bound(n_surface: int) -> np.uint64 | None:
    """The hash below which one of ``n_surface`` surface points is used for the planes
    (:func:`hash_bound` of :data:`MAX_SURFACE`: a plane needs hundreds of points, not
    millions); None: all of them."""
    return hash_bound(MAX_SURFACE, n_surface)


def plane_points(surface_xyz: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """The surface points the planes use, of :func:`plane_bound` (``keys``: the points'
    hashes), in the order of their hashes."""
    return in_key_order(surface_xyz, keys, plane_bound(len(surface_xyz)))


def in_key_order(xyz: np.ndarray, keys: np.ndarray, bound: np.uint64 | None = None) -> np.ndarray:
    """The points whose ``keys`` lie below ``bound`` (None: all), in the order of their keys
    (equal keys in the points' order)."""
    keep = np.arange(len(keys)) if bound is None else np.flatnonzero(keys < bound)
    return xyz[keep[np.argsort(keys[keep], kind="stable")]]


def _measure_one(
    cid: int, pts: np.ndarray, probs: np.ndarray | None, env: _Surroundings | None
) -> CrackMeasure:
    """The row of crack ``cid`` with points ``pts`` (and their ``probs``)."""
    centroid = pts[0] + (pts - pts[0]).mean(axis=0)
    local = pts - centroid
    axes = pca_axes(local) if len(local) >= 3 else np.eye(3)
    normal = axes[:, 2] if env is None else env.normal(local, centroid, axes[:, 2])
    # In-plane axes: the crack's principal directions after projection onto the plane.
    flat = local - np.outer(local @ normal, normal)
    in_plane = pca_axes(flat)[:, :2] if len(flat) >= 3 else axes[:, :2]
    q = flat @ in_plane
    spacing = float(np.median(cKDTree(pts).query(pts, k=2)[0][:, 1])) if len(pts) >= 2 else 0.0
    around = None if env is None else env.around(cid, pts, q, (centroid, normal, in_plane))
    traces = trace_2d(q, spacing, around)
    lift = _Lift(q, local @ normal, centroid, normal, in_plane)
    trace3 = traces.main @ in_plane.T
    direction = pca_axes(trace3)[:, 0] if len(trace3) >= 2 else in_plane[:, 0]
    trend, plunge = _trend_plunge(direction)
    return CrackMeasure(
        id=int(cid),
        n_points=int(len(pts)),
        centroid_x=float(centroid[0]),
        centroid_y=float(centroid[1]),
        centroid_z=float(centroid[2]),
        length_m=float(traces.length),
        total_length_m=float(traces.total_length),
        n_branches=len(traces.branches),
        width_mean_m=float(traces.widths.mean()),
        width_max_m=float(traces.widths.max()),
        trend_deg=float(trend),
        plunge_deg=float(plunge),
        mean_prob=math.fsum(probs) / len(probs) if probs is not None else math.nan,
        traces=tuple(
            lift(simplify(t, TRACE_TOLERANCE * spacing)) for t in (traces.main, *traces.branches)
        ),
    )


def measure_cracks(
    xyz: np.ndarray,
    crack_ids: np.ndarray,
    probs: np.ndarray | None = None,
    surface_xyz: np.ndarray | None = None,
    lip_reach: float = LIP_REACH,
    threads: int | None = None,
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
        threads: Cracks measured at once (their heavy steps release the GIL); None = one per
            core. The rows do not depend on it.

    Returns:
        One :class:`CrackMeasure` per crack id, in increasing id order.
    """
    xyz = _check_xyz(xyz)
    n = xyz.shape[0]
    crack_ids = np.asarray(crack_ids)
    if crack_ids.shape != (n,):
        raise BadInputError(None, f"crack_ids must have shape ({n},), got {crack_ids.shape}")
    if probs is not None:
        probs = np.asarray(probs, dtype=np.float64)
        if probs.shape != (n,):
            raise BadInputError(None, f"probs must have shape ({n},), got {probs.shape}")
    if not (math.isfinite(lip_reach) and lip_reach >= 0):
        raise BadInputError(None, f"lip_reach must be >= 0 metres, got {lip_reach!r}")
    # The crack points in point_order (the surface's planes' sample in hash order, in
    # _Surroundings.of): the rows do not depend on the order the points come in.
    cracked = crack_points(xyz, crack_ids)
    xyz, crack_ids = xyz[cracked], crack_ids[cracked]
    probs = None if probs is None else probs[cracked]
    env = None
    if surface_xyz is not None:
        surface_xyz = _check_xyz(surface_xyz, "surface_xyz")
        env = _Surroundings.of(xyz, crack_ids, surface_xyz, lip_reach)

    def one(job: tuple[int, np.ndarray]) -> CrackMeasure:
        cid, idx = job
        return _measure_one(cid, xyz[idx], None if probs is None else probs[idx], env)

    # Largest cracks first, so that no thread is left with one at the end.
    return map_cracks(one, crack_runs(crack_ids), threads, largest_first=True)


def crack_runs(crack_ids: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(id, indices of its points, in their order) of each crack id but 0, in increasing id
    order."""
    cracked = np.flatnonzero(crack_ids != 0)  # most points are no crack's: not sorted
    if not cracked.size:
        return []
    order = cracked[np.argsort(crack_ids[cracked], kind="stable")]
    ids, starts = np.unique(crack_ids[order], return_index=True)
    ends = np.append(starts[1:], order.size)
    return [(int(c), order[s0:s1]) for c, s0, s1 in zip(ids, starts, ends, strict=True)]


def map_cracks(fn, jobs: list, threads: int | None, largest_first: bool) -> list:
    """``fn`` of each of the :func:`crack_runs` ``jobs``, in their order, run in ``threads``
    threads (None: one per core) taking the cracks by size, largest or smallest first."""
    from threadpoolctl import threadpool_limits

    threads = _cores() if threads is None else threads
    # numpy's BLAS in one thread: a crack's matrix products are small, and its idle threads
    # spun beside the cracks' (3.4 of 10.9 s of CPU, the benchmark scene's cracks one by one)
    with threadpool_limits(limits=1, user_api="blas"):
        if threads <= 1 or len(jobs) <= 1:
            return [fn(job) for job in jobs]
        sign = -1 if largest_first else 1
        by_size = sorted(range(len(jobs)), key=lambda k: sign * jobs[k][1].size)
        with ThreadPoolExecutor(threads) as pool:
            done = dict(zip(by_size, pool.map(fn, [jobs[k] for k in by_size]), strict=True))
    return [done[k] for k in range(len(jobs))]


def table_record(row: CrackMeasure) -> dict:
    """A row's table columns as a mapping, NaN as None."""
    rec = {k: getattr(row, k) for k in TABLE_COLUMNS}
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in rec.items()}


def write_crack_table(
    rows: Sequence[CrackMeasure],
    csv_path: str | Path,
    json_path: str | Path,
    *,
    overwrite: bool = False,
) -> None:
    """Write the crack table as CSV and JSON, atomically.

    The columns are :data:`TABLE_COLUMNS` (the traces are written by
    :mod:`pointcrack3d.io.traces`); NaN is written as ``nan`` in CSV and
    ``null`` in JSON. An empty list gives a header-only CSV and ``[]``. Both targets are
    checked before either is written.

    Raises:
        OutputExistsError: A target exists and ``overwrite`` is False.
    """
    names = list(TABLE_COLUMNS)
    if not overwrite:
        for p in (csv_path, json_path):
            if Path(p).exists():
                raise OutputExistsError(p)
    cells = ([repr(getattr(row, k)) for k in names] for row in rows)
    write_csv(csv_path, names, cells, overwrite=overwrite)
    records = [table_record(row) for row in rows]
    with atomic_path(json_path, overwrite=overwrite) as tmp:
        Path(tmp).write_text(json.dumps(records, indent=2) + "\n")


def read_crack_table(json_path: str | Path) -> list[CrackMeasure] | None:
    """The rows of a crack table written by :func:`write_crack_table` (its JSON; no traces),
    or None when the file is missing or not such a table."""
    try:
        records = json.loads(Path(json_path).read_text())
        rows = [
            CrackMeasure(**{k: math.nan if rec[k] is None else rec[k] for k in TABLE_COLUMNS})
            for rec in records
        ]
    except (OSError, ValueError, TypeError, KeyError):
        return None
    return rows


class SurfaceCells:
    """The grid cells of side ``radius`` within one cell (26 neighbours) of a crack point; the
    grid has a corner ``2 * radius`` below the crack points' lowest corner.

    Built from the crack points alone, so a scan read in chunks or blocks can pick its
    surface points near the cracks (:meth:`near`) one part at a time.
    """

    def __init__(self, crack_xyz: np.ndarray, radius: float = SURFACE_REACH) -> None:
        crack_xyz = np.asarray(crack_xyz, dtype=np.float64).reshape(-1, 3)
        self.radius = float(radius)
        self.empty = len(crack_xyz) == 0
        if self.empty:
            return
        self.origin = crack_xyz.min(axis=0) - 2 * self.radius
        cells = np.floor((crack_xyz - self.origin) / self.radius).astype(np.int64)
        self.lo = cells.min(axis=0) - 1  # the dilated cells lie in [lo, hi] on every axis
        self.hi = cells.max(axis=0) + 1
        self.span = self.hi - self.lo + 1
        # Within [lo, hi] a neighbour's key is the cell's plus a fixed offset.
        self.keys = _dilated_keys(cells, 1, self._key)
        self._table = None  # a bool per cell of [lo, hi], where that is small: O(1) lookups
        n_cells = math.prod(int(v) for v in self.span)
        if n_cells <= DENSE_CELLS:
            self._table = np.zeros(n_cells, dtype=bool)
            self._table[self.keys] = True

    def _key(self, cells: np.ndarray) -> np.ndarray:
        c = cells - self.lo
        return (c[:, 0] * self.span[1] + c[:, 1]) * self.span[2] + c[:, 2]

    def near(self, xyz: np.ndarray, skip: np.ndarray | None = None) -> np.ndarray:
        """(N,) bool: the points of ``xyz`` in one of the cells (False where ``skip``, an
        (N,) bool, is True)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        skip = np.zeros(len(xyz), dtype=bool) if skip is None else np.asarray(skip, dtype=bool)
        out = np.zeros(len(xyz), dtype=bool)
        if self.empty or not len(xyz):
            return out
        if self._table is not None:
            _in_table(xyz, skip, self.origin, self.radius, self.lo, self.hi, self.span,
                      self._table, out)  # fmt: skip
            return out
        with np.errstate(invalid="ignore"):
            cells = np.floor((xyz - self.origin) / self.radius)
            inside = ((cells >= self.lo) & (cells <= self.hi)).all(axis=1) & ~skip
        if inside.any():
            out[inside] = np.isin(self._key(cells[inside].astype(np.int64)), self.keys)
        return out


@numba.njit(cache=True, nogil=True)
def _in_table(xyz, skip, origin, side, lo, hi, span, table, out):  # pragma: no cover - compiled
    """``out[i]``: point i is not skipped and its cell of side ``side`` from ``origin`` lies
    in [lo, hi] and is set in ``table`` (keys as :meth:`SurfaceCells._key`); NaN is outside."""
    for i in range(xyz.shape[0]):
        if skip[i]:
            continue
        key = 0
        inside = True
        for a in range(3):
            c = np.floor((xyz[i, a] - origin[a]) / side)
            if not (c >= lo[a] and c <= hi[a]):
                inside = False
                break
            key = key * span[a] + (int(c) - lo[a])
        out[i] = inside and table[key]


def surface_near(
    xyz: np.ndarray, crack_mask: np.ndarray, radius: float = SURFACE_REACH
) -> np.ndarray:
    """Non-crack points in the grid cell of a crack point or in one of its 26 neighbours
    (:class:`SurfaceCells`).

    A cheap superset of the surface within ``radius`` of any crack, to pass as
    ``surface_xyz`` to :func:`measure_cracks` without building a tree over a whole scan.

    Returns:
        (S, 3) float64 coordinates, in input order.
    """
    crack_mask = np.asarray(crack_mask, dtype=bool)
    if not crack_mask.any():
        return np.zeros((0, 3))
    cells = SurfaceCells(xyz[crack_mask], radius)
    return xyz[cells.near(xyz, skip=crack_mask)]
