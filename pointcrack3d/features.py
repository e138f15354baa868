"""Input features of every point: colour, intensity and local shape descriptors; normalisation.

:class:`CloudFeatures` assembles the columns the network takes beside xyz (paper Table III:
colour and intensity; and "local", below); :class:`FeatureNormalizer` scales them to [0, 1]
with statistics fitted on the training data, which travel in the model file (paper §III-A).

**Per-scan scaling of colour and intensity.** Scanners write intensity in their own units
(FARO 0–2047, LAS 0–65535, floats in [0, 1], signed dB-like values) and colour under their own
light, so a range fitted on one kind of scan says nothing about the next. With the "robust"
rule (:func:`robust_scale`, recorded in the model file) each scan's colour channels and
intensity are first put on one scale of their own, by the scan's median and median absolute
deviation, so that what the network sees is how a point differs from the rest of its scan.
Models without the rule ("none") see the raw values; a scan outside their training range is
clipped to it, with a warning (:class:`RangeCheck`).

**Local shape descriptors** (not in the paper: its network saw xyz, colour and intensity only).
The network sees each tile down-sampled to ``n_points`` (about 1.6 cm apart for 1024 points in
a 0.5 m cube), coarser than a 5 mm crack. These descriptors summarise each point's
neighbourhood in the full-resolution scan, before down-sampling, so that the points the network
sees still carry what the finer points around them showed.

Columns, for each neighbourhood of the ``k`` nearest points (the point itself included) in
:data:`SCALES`, from the eigenvalues l0 <= l1 <= l2 of the neighbourhood's covariance:

- ``curvature_k`` = l0 / (l0 + l1 + l2), 0 on a plane, 1/3 when isotropic;
- ``linearity_k`` = (l2 - l1) / l2, 1 along a line of points;
- ``offset_k`` = the point's distance from the neighbourhood's best-fit plane, over
  sqrt(l0 + l1 + l2) (unitless: the same for a scan at any point spacing);

and ``density`` = log(d) minus the median of log(d) over the point's 32 nearest points, with d
the distance to the point's 8th nearest neighbour (at least 1 µm), clipped to [-3, 3]: positive
where the scan is locally sparser than around it, as inside a crack. All columns depend only on
the shape of the points near each one: they are unchanged by translation, rotation and uniform
scaling of the cloud (down to the 1 µm floor).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numba
import numpy as np

from pointcrack3d.bounds import bounds
from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.sampling import coordinate_hashes

__all__ = [
    "CONTRAST_FEATURES",
    "DESCRIPTOR_NAMES",
    "FEATURE_COLUMNS",
    "SCALES",
    "SCAN_SCALINGS",
    "CloudFeatures",
    "FeatureNormalizer",
    "LocalShape",
    "RangeCheck",
    "cloud_features",
    "channels",
    "column_names",
    "local_descriptors",
    "robust_apply",
    "robust_scale",
    "robust_stats",
    "thin_to_spacing",
]

#: Neighbourhood sizes (k nearest points, the point included) of the shape columns.
SCALES = (16, 64)
#: Neighbour whose distance measures the local spacing, and the neighbours it is compared with.
DENSITY_K, DENSITY_NEIGHBOURS = 8, 32
DENSITY_CLIP = 3.0
#: Distances (m) below this count as this, so coincident points keep a finite log.
SPACING_FLOOR = 1e-6
#: Column names, in order.
DESCRIPTOR_NAMES = tuple(
    f"{name}_{k}" for k in SCALES for name in ("curvature", "linearity", "offset")
) + ("density",)

_CHUNK = 65536


#: Points per leaf of the descriptors' k-d trees: the queries ask for 65 neighbours, so larger
#: leaves than pykdtree's 16 build faster (10 M points: 0.87 against 1.21 s) and query as fast;
#: ties are put in index order whatever the tree (:func:`_query`), so the neighbours are the same.
LEAF_SIZE = 64

#: Neighbours asked for beyond the k needed, so that points tied in distance with the k-th
#: are all seen and the tie goes to the lower index.
TIE_EXTRA = 16


def _query(
    tree, pts: np.ndarray, k: int, n_pool: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest pool points of ``pts``, nearest first. With ``n_pool``, points at
    equal distances come in index order (scans rounded to the millimetre hold many such ties,
    which a k-d tree otherwise breaks by its own build; a block of a scan then differs from the
    whole scan): k + 1 are asked for, and where the k-th and the next tie, k +
    :data:`TIE_EXTRA`, so that the tie's points are all seen."""
    if n_pool is None:
        dist, idx = tree.query(pts, k=k)
        return _shaped(dist, idx, len(pts), k)
    m = min(k + 1, n_pool)
    dist, idx = _shaped(*tree.query(pts, k=m), len(pts), m)
    if m > k:
        edge = np.flatnonzero(dist[:, k - 1] == dist[:, k])
        dist, idx = dist[:, :k], idx[:, :k]
        if edge.size:
            wide = min(k + TIE_EXTRA, n_pool)
            d_e, i_e = _shaped(*tree.query(pts[edge], k=wide), edge.size, wide)
            d_e, i_e = _by_index(d_e, i_e)
            dist[edge], idx[edge] = d_e[:, :k], i_e[:, :k]
    tied = np.flatnonzero((dist[:, 1:] == dist[:, :-1]).any(axis=1))
    if tied.size:
        dist[tied], idx[tied] = _by_index(dist[tied], idx[tied])
    return np.ascontiguousarray(dist), np.ascontiguousarray(idx)


def _shaped(dist, idx, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(dist).reshape(n, k), np.asarray(idx, np.int64).reshape(n, k)


def _by_index(dist: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row ordered by distance, then by index."""
    order = np.lexsort((idx, dist), axis=-1)
    return np.take_along_axis(dist, order, axis=1), np.take_along_axis(idx, order, axis=1)


def _log_distance(d: np.ndarray) -> np.ndarray:
    """log of distances, those below :data:`SPACING_FLOOR` taken as it."""
    return np.log(np.maximum(d, SPACING_FLOOR))


@numba.njit(cache=True, nogil=True)
def _unknown(flat, values):  # pragma: no cover - compiled
    """The indices of ``flat`` whose ``values`` are NaN, each once (first seen first); their
    values are set to -inf (pending)."""
    out = np.empty(flat.size, dtype=np.int64)
    m = 0
    for j in flat:
        if np.isnan(values[j]):
            values[j] = -np.inf
            out[m] = j
            m += 1
    return out[:m]


@numba.njit(cache=True, inline="always")
def _reach(dist, q, c, whole):  # pragma: no cover - compiled
    """How far from the query's neighbour ``c`` every pool point off the query's list lies,
    at least: the farthest listed one's distance R less the neighbour's d, with a margin of
    the distances' size, far above their rounding (a few ulps of R); inf where the list is
    the whole pool."""
    if whole:
        return np.inf
    return dist[q, dist.shape[1] - 1] * (1.0 - 1e-12) - dist[q, c] * (1.0 + 1e-12)


@numba.njit(cache=True, nogil=True)
def _owners(idx, dist, k_nb, known, whole, slot, own):  # pragma: no cover - compiled
    """``own[q, c]``: pool point ``idx[q, c]`` (c < ``k_nb``), whose ``known`` spacing is
    NaN, has its spacing looked for on query q's list, the list on which it has the widest
    :func:`_reach` (the first of equals): if any list holds all its nearest points, that one
    does. ``slot``: -1 per pool point (scratch, left as it was; int32 holds the places
    q * k_nb + c)."""
    m = idx.shape[0]
    touched = np.empty(m * k_nb, dtype=np.int64)
    n = 0
    for q in range(m):
        for c in range(k_nb):
            own[q, c] = False
            p = idx[q, c]
            if not np.isnan(known[p]):
                continue
            reach = _reach(dist, q, c, whole)
            if reach <= 0.0:
                continue
            at = slot[p]
            if at < 0:
                slot[p] = q * k_nb + c
                touched[n] = p
                n += 1
            elif reach > _reach(dist, at // k_nb, at % k_nb, whole):
                slot[p] = q * k_nb + c
    for t in range(n):
        at = slot[touched[t]]
        own[at // k_nb, at % k_nb] = True
        slot[touched[t]] = -1


@numba.njit(cache=True, parallel=True)
def _spacing_in_sets(pool, idx, dist, k_nb, k_own, known, whole, slot, out):  # pragma: no cover
    """``out[q, c]``: the distance from pool point ``idx[q, c]`` (c < ``k_nb``) to its
    ``k_own``-th nearest pool point (itself first), where the query's neighbours ``idx[q]``
    (at ``dist[q]``, nearest first) are sure to hold all of them, else NaN (and NaN where
    ``known`` is not NaN: nothing to do, and where another query's list is the one looked at,
    :func:`_owners`; ``slot``: its scratch). Every pool point off the list lies at least
    :func:`_reach` from a neighbour: a neighbour whose k_own-th nearest on the list is nearer
    than that has it for its own (``whole``: the list is the whole pool, always so). The
    distances are computed as the k-d tree computes them, so they are the same numbers, on
    whichever list."""
    m, k = idx.shape
    own = np.empty((m, k_nb), dtype=np.bool_)
    _owners(idx, dist, k_nb, known, whole, slot, own)
    for q in numba.prange(m):
        pts = np.empty((k, 3))
        for e in range(k):
            pts[e] = pool[idx[q, e]]
        d2 = np.empty(k)
        best = np.empty(k_own)
        for c in range(k_nb):
            out[q, c] = np.nan
            if not own[q, c]:
                continue
            reach = _reach(dist, q, c, whole)
            limit = reach * reach
            for e in range(k):
                dx = pts[e, 0] - pts[c, 0]
                dy = pts[e, 1] - pts[c, 1]
                dz = pts[e, 2] - pts[c, 2]
                d2[e] = dx * dx + dy * dy + dz * dz
            n_in = 0  # the k_own smallest squared distances under the limit, ascending
            for e in range(k):
                v = d2[e]
                if v >= limit or (n_in == k_own and v >= best[k_own - 1]):
                    continue
                at = min(n_in, k_own - 1)
                n_in = min(n_in + 1, k_own)
                while at > 0 and best[at - 1] > v:
                    best[at] = best[at - 1]
                    at -= 1
                best[at] = v
            if n_in == k_own:
                d = np.sqrt(best[k_own - 1])
                if d < reach:
                    out[q, c] = d


@numba.njit(cache=True, parallel=True)
def _shape_kernel(xyz, pts, idx, ks, out):  # pragma: no cover - compiled
    """For each query point and each k in ``ks``: curvature, linearity, offset (3 columns)."""
    m = idx.shape[0]
    for q in numba.prange(m):
        cov = np.empty((3, 3))
        for s in range(ks.size):
            k = ks[s]
            cx = cy = cz = 0.0
            for j in range(k):
                p = idx[q, j]
                cx += xyz[p, 0]
                cy += xyz[p, 1]
                cz += xyz[p, 2]
            cx /= k
            cy /= k
            cz /= k
            cov[:, :] = 0.0
            for j in range(k):
                p = idx[q, j]
                dx = xyz[p, 0] - cx
                dy = xyz[p, 1] - cy
                dz = xyz[p, 2] - cz
                cov[0, 0] += dx * dx
                cov[0, 1] += dx * dy
                cov[0, 2] += dx * dz
                cov[1, 1] += dy * dy
                cov[1, 2] += dy * dz
                cov[2, 2] += dz * dz
            cov[1, 0] = cov[0, 1]
            cov[2, 0] = cov[0, 2]
            cov[2, 1] = cov[1, 2]
            cov /= k
            evals, evecs = np.linalg.eigh(cov)
            l0 = max(evals[0], 0.0)
            l1 = max(evals[1], 0.0)
            l2 = max(evals[2], 0.0)
            total = l0 + l1 + l2
            c = 3 * s
            if total > 0:
                out[q, c] = l0 / total
                off = (
                    (pts[q, 0] - cx) * evecs[0, 0]
                    + (pts[q, 1] - cy) * evecs[1, 0]
                    + (pts[q, 2] - cz) * evecs[2, 0]
                )
                out[q, c + 2] = abs(off) / np.sqrt(total)
            else:
                out[q, c] = 0.0
                out[q, c + 2] = 0.0
            out[q, c + 1] = (l2 - l1) / l2 if l2 > 0 else 0.0


def thin_to_spacing(
    xyz: np.ndarray, spacing: float, origin: np.ndarray | None = None
) -> np.ndarray:
    """Indices (sorted) of one point per occupied cube of side ``spacing``, the cubes' corners
    on a grid anchored at ``origin`` (default: the points' minimum corner).

    The point kept in each cube is the one whose coordinates hash lowest: a pseudo-random
    choice that depends on the points, not on their order, and not on where in its cube a
    point lies (keeping the point nearest the centre would keep the points nearest the cubes'
    mid-planes and hide the scanner's noise). Identical points tie to the lower index.
    """
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    # Cube indices per axis, compared as rows: no combined key to overflow on a wide survey.
    origin = bounds(xyz)[0] if origin is None else np.asarray(origin, np.float64)
    cell = np.floor((xyz - origin) / spacing).astype(np.int64)
    h = coordinate_hashes(xyz)
    order = np.lexsort((np.arange(len(xyz)), h, cell[:, 2], cell[:, 1], cell[:, 0]))
    first = np.ones(order.size, bool)
    first[1:] = False
    for axis in range(3):  # a column at a time: no (N, 3) temporaries
        c = cell[order, axis]
        first[1:] |= c[1:] != c[:-1]
    return np.sort(order[first])


def _from_origin(xyz: np.ndarray, origin: np.ndarray | None) -> np.ndarray:
    """Contiguous float64 ``xyz`` less ``origin`` (default: their minimum corner)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if not len(xyz):
        return xyz
    return np.ascontiguousarray(xyz - (bounds(xyz)[0] if origin is None else origin))


class LocalShape:
    """The descriptors of any points of one cloud, computed on demand.

    Detection needs them only at the points the network sees (a few per cent of a dense scan),
    so they are computed for given indices, each in the context of the whole cloud, and the
    spacing of each point is kept once computed. Not for several threads at once (the kept
    spacings are filled in place).

    Args:
        xyz: (N, 3) coordinates (float64; ``origin`` is removed first).
        spacing: When given (metres, > 0), neighbourhoods are drawn from the cloud thinned to
            one point per cube of that side (:func:`thin_to_spacing`), so that a scan denser
            than that is described at the same scale as one at that spacing: k nearest points
            of a scan at 1.6 mm span a fifth of the area they span at 3.5 mm, and the
            scanner's noise, the same in millimetres, weighs more there. A scan sparser than
            ``spacing`` is barely thinned. None: every point (the columns are then unchanged
            by uniform scaling, module docstring).
        origin: The corner the coordinates are taken from and the thinning's cubes are
            anchored at (default: the cloud's minimum corner; a block of a scan passes the
            scan's, so that its descriptors are the scan's).
    """

    def __init__(
        self, xyz: np.ndarray, spacing: float | None = None, origin: np.ndarray | None = None
    ) -> None:
        from pykdtree.kdtree import KDTree

        local = _from_origin(xyz, origin)
        self.n = len(local)
        self._query_xyz = local
        if spacing is not None and self.n:
            if not (np.isfinite(spacing) and spacing > 0):
                raise ConfigError(f"tile.descriptor_spacing must be > 0 or none, got {spacing!r}")
            local = np.ascontiguousarray(local[thin_to_spacing(local, spacing, np.zeros(3))])
        self._local = local  # the neighbourhood pool
        self.n_pool = len(local)
        self._tree = KDTree(self._local, leafsize=LEAF_SIZE) if self.n_pool >= 2 else None
        self._log_spacing = np.full(self.n_pool, np.nan)
        self._slot = np.full(self.n_pool, -1, dtype=np.int32)  # scratch of _owners

    def _spacing(self, idx: np.ndarray) -> np.ndarray:
        """log of the distance to the 8th neighbour of pool points ``idx`` (any shape)."""
        flat = idx.reshape(-1)
        todo = _unknown(flat, self._log_spacing)  # now -inf: pending
        if todo.size:
            k = min(DENSITY_K + 1, self.n_pool)  # the first neighbour is the point itself
            try:
                dist, _ = _query(self._tree, self._local[todo], k)
                self._log_spacing[todo] = _log_distance(dist[:, -1])
            finally:  # never left pending
                left = todo[self._log_spacing[todo] == -np.inf]
                self._log_spacing[left] = np.nan
        return self._log_spacing[flat].reshape(idx.shape)

    def at(self, index: np.ndarray, chunk: int = _CHUNK) -> np.ndarray:
        """(len(index), len(DESCRIPTOR_NAMES)) float32 descriptors of points ``index``.

        A cloud of fewer points than a neighbourhood uses all its points; a neighbourhood of
        coincident points gives zeros.
        """
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        out = np.zeros((index.size, len(DESCRIPTOR_NAMES)), np.float32)
        n = self.n_pool
        if n < 2 or index.size == 0:
            return out
        k_max = min(max(max(SCALES), DENSITY_NEIGHBOURS), n)
        k_nb = min(DENSITY_NEIGHBOURS, n)
        k_own = min(DENSITY_K + 1, n)
        ks = np.array([min(k, n) for k in SCALES], np.int64)
        chunk = min(chunk, (2**31 - 1) // k_nb)  # _owners' places q * k_nb + c in int32
        for lo in range(0, index.size, chunk):
            sel = index[lo : lo + chunk]
            pts = self._query_xyz[sel]
            dist, idx = _query(self._tree, pts, k_max, n)
            block = np.empty((len(sel), 3 * len(SCALES)))
            _shape_kernel(self._local, pts, idx, ks, block)
            # The point's own spacing: the distance to its 8th neighbour besides itself, the
            # nearest pool point standing for it where it is not in the pool.
            own = _log_distance(dist[:, k_own - 1])
            near = np.empty((len(sel), k_nb))
            _spacing_in_sets(self._local, idx, dist, k_nb, k_own, self._log_spacing,
                             k_max == n, self._slot, near)  # fmt: skip
            found = ~np.isnan(near)
            self._log_spacing[idx[:, :k_nb][found]] = _log_distance(near[found])
            rel = own - np.median(self._spacing(idx[:, :k_nb]), axis=1)
            out[lo : lo + chunk, :-1] = block
            out[lo : lo + chunk, -1] = np.clip(rel, -DENSITY_CLIP, DENSITY_CLIP)
        return out


def local_descriptors(xyz: np.ndarray, spacing: float | None = None) -> np.ndarray:
    """The :data:`DESCRIPTOR_NAMES` columns of every point of ``xyz``, (N, C) float32
    (``spacing``: see :class:`LocalShape`)."""
    shape = LocalShape(xyz, spacing)
    return shape.at(np.arange(shape.n))


#: Neighbourhoods (k nearest points of the full-resolution scan, the point included) the
#: contrast columns are taken over.
CONTRAST_K = (16, 64)

#: Feature names understood by :func:`cloud_features`, with their column counts: the scan's
#: colour and intensity (paper Table III), the full-resolution shape descriptors, and the
#: colour's and intensity's contrast to the nearest points (one column per channel and k of
#: :data:`CONTRAST_K`, k outer).
FEATURE_COLUMNS = {
    "rgb": 3,
    "intensity": 1,
    "local": len(DESCRIPTOR_NAMES),
    "rgb_contrast": 3 * len(CONTRAST_K),
    "intensity_contrast": len(CONTRAST_K),
}
#: The contrast features (each needs more memory per point: see :mod:`pointcrack3d.stream`).
CONTRAST_FEATURES = ("rgb_contrast", "intensity_contrast")
#: Features taken from each point's neighbours: a block of a scan needs a halo for them.
NEIGHBOURHOOD_FEATURES = ("local", *CONTRAST_FEATURES)
_CONTRAST = "_contrast"
_CONTRAST_ROWS = 8192
#: Rules that put a scan's colour and intensity on one scale before the min-max scaling.
SCAN_SCALINGS = ("none", "robust")
#: Robust z-scores are clipped to this many (robust) standard deviations, then mapped to [0, 1].
ROBUST_CLIP = 4.0
#: Points the scan's median and spread are taken from (an even stride through the scan).
ROBUST_SAMPLE = 1_000_000


def column_names(names: Sequence[str]) -> list[str]:
    """One name per feature column of ``names``, in order (for messages and ``info``)."""
    out: list[str] = []
    for name in names:
        if name == "rgb":
            out += ["red", "green", "blue"]
        elif name == "local":
            out += list(DESCRIPTOR_NAMES)
        elif name.endswith(_CONTRAST):
            base = column_names([name[: -len(_CONTRAST)]])
            out += [f"{b}_contrast_{k}" for k in CONTRAST_K for b in base]
        else:
            out.append(name)
    return out


def robust_stats(values: np.ndarray, sample: int = ROBUST_SAMPLE) -> list[tuple[float, float]]:
    """Per column of (N,) or (N, C) ``values``, the (centre, spread) :func:`robust_scale`
    uses: the median and 1.4826 MAD of every ``max(1, N // sample)``-th value; NaN spread for
    a column without finite values, 0 for a constant one (see :func:`robust_scale`)."""
    flat = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    step = max(1, len(flat) // sample) if sample else 1
    stats = []
    for c in range(flat.shape[1]):
        ref = flat[::step, c]
        ref = ref[np.isfinite(ref)]
        if ref.size == 0:
            stats.append((0.0, math.nan))
            continue
        med = float(np.median(ref))
        spread = 1.4826 * float(np.median(np.abs(ref - med)))
        if not spread > 0:
            q1, q3 = np.percentile(ref, [25, 75])
            spread = float(q3 - q1) / 1.349
        if not spread > 0:
            spread = float(ref.std())
        stats.append((med, spread if spread > 0 else 0.0))
    return stats


def robust_apply(values: np.ndarray, stats: Sequence[tuple[float, float]]) -> np.ndarray:
    """``values`` scaled by the per-column ``stats`` of :func:`robust_stats`, float32."""
    v = np.asarray(values, dtype=np.float64)
    flat = v.reshape(len(v), -1)
    out = np.full(flat.shape, 0.5, np.float32)
    for c, (med, spread) in enumerate(stats):
        if spread > 0:
            z = np.clip((flat[:, c] - med) / spread, -ROBUST_CLIP, ROBUST_CLIP)
            out[:, c] = np.nan_to_num(0.5 + z / (2 * ROBUST_CLIP), nan=0.5)
    return out.reshape(v.shape)


def robust_scale(values: np.ndarray, sample: int = ROBUST_SAMPLE) -> np.ndarray:
    """Per column of (N,) or (N, C) ``values``: (v - median) / (1.4826 MAD), clipped to
    ±:data:`ROBUST_CLIP` and mapped linearly to [0, 1] (0.5 at the median), float32.

    The scale is the scan's own, so the result does not depend on the units (any positive
    scale and offset of a column give the same values). Where the MAD is 0 (over half the
    points share one value) the interquartile range, then the standard deviation stands in;
    a constant column gives 0.5. A missing value (NaN) does not enter the statistics and
    becomes 0.5, the scan's median; a column of NaN only, 0.5 throughout. The statistics come
    from every ``max(1, N // sample)``-th value (:func:`robust_stats`).
    """
    return robust_apply(values, robust_stats(values, sample))


def missing_feature(path, name: str) -> BadInputError:
    """The error for a scan without the colour or intensity a model needs."""
    return BadInputError(
        path,
        f"the model needs feature '{name}' but the cloud has no {name}; use a scan with {name} "
        "or a model trained without it",
    )


class CloudFeatures:
    """The raw per-point features beside xyz of one cloud, for any of its points on demand.

    Columns come in the order of ``names``: "rgb" gives 3 (0..255), "intensity" 1, "local" the
    :data:`~pointcrack3d.descriptors.DESCRIPTOR_NAMES` columns, computed from the whole cloud
    only for the points asked for (detection needs them only at the tiles' samples);
    "rgb_contrast" and "intensity_contrast" each channel's value minus its mean over the
    point's k nearest points of the whole cloud (the point included), for each k of
    :data:`CONTRAST_K` (a dark crack among light rock is negative however the tile is
    down-sampled; ties in distance go to the lower index, as the descriptors'). With
    ``scan_scaling="robust"`` colour and intensity are first scaled by the whole scan's
    statistics (:func:`robust_scale`). A block of a larger scan passes the scan's
    ``scan_stats`` (name -> :func:`robust_stats`, see :func:`scan_statistics`) and ``origin``
    (see :class:`LocalShape`), so its features are those of the whole scan.

    Raises:
        ConfigError: A name is not a known feature.
        BadInputError: The cloud lacks a requested attribute (names the file when known).
    """

    def __init__(
        self,
        cloud: PointCloud,
        names: Sequence[str],
        descriptor_spacing: float | None = None,
        scan_scaling: str = "none",
        scan_stats: dict[str, list[tuple[float, float]]] | None = None,
        origin: np.ndarray | None = None,
    ) -> None:
        if scan_scaling not in SCAN_SCALINGS:
            raise ConfigError(
                f"model.scan_scaling must be one of {list(SCAN_SCALINGS)}, got {scan_scaling!r}"
            )
        self.names = tuple(names)
        self._columns: list[np.ndarray | None] = []
        self._stats: list[list[tuple[float, float]] | None] = []  # robust scaling, per name
        self._shape = self._near = None
        for name in self.names:
            if name not in FEATURE_COLUMNS:
                raise ConfigError(f"unknown feature {name!r}; known: {sorted(FEATURE_COLUMNS)}")
            stats = None
            if name == "local":
                self._shape = self._shape or LocalShape(cloud.xyz, descriptor_spacing, origin)
                value = None
            else:
                base = name.removesuffix(_CONTRAST)
                value = getattr(cloud, base)
                if value is None:
                    raise missing_feature(cloud.meta.get("path"), base)
                value = np.asarray(value).reshape(len(cloud), -1)
                if scan_scaling == "robust":  # scaled when taken: only the points asked for
                    stats = robust_stats(value) if scan_stats is None else scan_stats[base]
                if base != name:  # every point's scaled value, for the neighbours' means
                    value, stats = _scaled_all(value, stats), None
            self._columns.append(value)
            self._stats.append(stats)
        if any(name.endswith(_CONTRAST) for name in self.names):
            shape = self._shape
            if shape is not None and shape.n_pool == shape.n >= 2:  # every point: one tree
                self._near = _Nearest(shape._query_xyz, shape._tree)
            else:
                self._near = _Nearest(_from_origin(cloud.xyz, origin))
        self.n_columns = sum(FEATURE_COLUMNS[name] for name in self.names)

    def take(self, index: np.ndarray, chunk: int = _CHUNK) -> np.ndarray:
        """(len(index), n_columns) float32 features of the points ``index``."""
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        out = np.empty((index.size, self.n_columns), np.float32)
        for lo in range(0, max(index.size, 1), chunk):
            self._take(index[lo : lo + chunk], out[lo : lo + chunk])
        return out

    def _take(self, index: np.ndarray, out: np.ndarray) -> None:
        near = None
        if self._near is not None and index.size:
            near = self._near.query(index, max(CONTRAST_K))
        col = 0
        for name, values, stats in zip(self.names, self._columns, self._stats, strict=True):
            width = FEATURE_COLUMNS[name]
            if values is None:
                out[:, col : col + width] = self._shape.at(index)
            elif name.endswith(_CONTRAST):
                out[:, col : col + width] = _contrast(values, index, near)
            else:
                out[:, col : col + width] = _scaled(values, stats, index)
            col += width


def _scaled(values: np.ndarray, stats, index) -> np.ndarray:
    part = values[index]
    return part.astype(np.float32) if stats is None else robust_apply(part, stats)


def _scaled_all(values: np.ndarray, stats) -> np.ndarray:
    """Every row of ``values`` scaled (float32), a slice at a time (the scaling works in
    float64)."""
    out, step = np.empty(values.shape, np.float32), 16 * _CHUNK
    for lo in range(0, len(values), step):
        out[lo : lo + step] = _scaled(values, stats, slice(lo, lo + step))
    return out


def _contrast(scaled: np.ndarray, index: np.ndarray, near: np.ndarray | None) -> np.ndarray:
    """(len(index), C * len(CONTRAST_K)) each point's (scaled) value less its neighbours'
    mean, a few thousand rows at a time (a row gathers 64 neighbours' values)."""
    c = scaled.shape[1]
    out = np.zeros((index.size, c * len(CONTRAST_K)), np.float32)
    if near is None:
        return out
    for lo in range(0, index.size, _CONTRAST_ROWS):
        rows = slice(lo, lo + _CONTRAST_ROWS)
        own, around = scaled[index[rows]], scaled[near[rows]]
        for j, k in enumerate(CONTRAST_K):
            out[rows, j * c : (j + 1) * c] = own - around[:, :k].mean(axis=1)
    return out


class _Nearest:
    """The nearest points of points of ``local`` (coordinates taken from their origin), ties
    in distance to the lower index, by its k-d tree ``tree`` (default: built here)."""

    def __init__(self, local: np.ndarray, tree=None) -> None:
        from pykdtree.kdtree import KDTree

        self.n, self._xyz = len(local), local
        self._tree = tree if tree is not None or not self.n else KDTree(local, leafsize=LEAF_SIZE)

    def query(self, index: np.ndarray, k: int) -> np.ndarray:
        """(len(index), min(k, n)) indices of the nearest points of points ``index``."""
        return _query(self._tree, self._xyz[index], min(k, self.n), self.n)[1]


def channels(names: Sequence[str]) -> tuple[str, ...]:
    """The cloud's colour / intensity attributes that features ``names`` read, in order."""
    return tuple(dict.fromkeys(n.removesuffix(_CONTRAST) for n in names if n != "local"))


def scan_statistics(cloud: PointCloud, names: Sequence[str]) -> dict:
    """name -> :func:`robust_stats` of the colour / intensity among ``names`` (their contrast
    columns included)."""
    out = {}
    for name in channels(names):
        value = getattr(cloud, name, None)
        if value is not None:
            out[name] = robust_stats(np.asarray(value).reshape(len(cloud), -1))
    return out


def cloud_features(
    cloud: PointCloud,
    names: Sequence[str],
    descriptor_spacing: float | None = None,
    scan_scaling: str = "none",
) -> np.ndarray:
    """The raw features of every point, (N, C) float32 (see :class:`CloudFeatures`)."""
    source = CloudFeatures(cloud, names, descriptor_spacing, scan_scaling)
    return source.take(np.arange(len(cloud)))


class FeatureNormalizer:
    """Min-max scaling of features to [0, 1], fitted on the training set (paper §III-A).

    The statistics travel inside the model file as :meth:`to_dict`, with the per-scan rule the
    features were made with (``scan_scaling``, see :class:`CloudFeatures`). Values outside the
    training range are clipped to [0, 1] (:class:`RangeCheck` warns when that is more than a
    few points); a constant column maps to 0.

    Attributes:
        low: (C,) float64 per-column minimum.
        high: (C,) float64 per-column maximum.
        scan_scaling: "none" or "robust".
    """

    def __init__(self, low: np.ndarray, high: np.ndarray, scan_scaling: str = "none") -> None:
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        if self.low.shape != self.high.shape:
            raise BadInputError(None, f"low {self.low.shape} and high {self.high.shape} differ")
        if scan_scaling not in SCAN_SCALINGS:
            raise BadInputError(None, f"unknown per-scan scaling {scan_scaling!r}")
        self.scan_scaling = scan_scaling

    @classmethod
    def fit(cls, feats: np.ndarray, scan_scaling: str = "none") -> FeatureNormalizer:
        """Fit on (N, C) training features (every training cloud concatenated)."""
        feats = np.asarray(feats, dtype=np.float64)
        if feats.ndim != 2 or feats.shape[0] == 0:
            raise BadInputError(None, f"features must be (N, C) with N >= 1, got {feats.shape}")
        return cls(feats.min(axis=0), feats.max(axis=0), scan_scaling)

    def transform(self, feats: np.ndarray) -> np.ndarray:
        """(..., C) features scaled to [0, 1] as float32."""
        feats = np.asarray(feats, dtype=np.float64)
        if feats.shape[-1:] != self.low.shape:
            raise BadInputError(
                None, f"features have {feats.shape[-1:]} columns, normaliser {self.low.shape}"
            )
        span = self.high - self.low
        span = np.where(span > 0, span, 1.0)
        return np.clip((feats - self.low) / span, 0.0, 1.0).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able statistics."""
        return {
            "kind": "minmax",
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "scan_scaling": self.scan_scaling,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureNormalizer:
        """Inverse of :meth:`to_dict`; raises BadInputError on a malformed mapping."""
        try:
            if data.get("kind", "minmax") != "minmax":
                raise ValueError(f"unknown kind {data.get('kind')!r}")
            low, high = np.asarray(data["low"], float), np.asarray(data["high"], float)
            return cls(low, high, str(data.get("scan_scaling", "none")))
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise BadInputError(None, f"bad feature normalisation statistics: {exc}") from None


class RangeCheck:
    """Counts, over the feature rows a scan gives, the values outside a normaliser's training
    range, and words a warning for each column where that is more than a few points.

    A column is reported when over ``share`` of its values lie outside the training range by
    more than ``margin`` of its width: as when intensity in a scanner's units (1600–3600) meets
    a model trained on 0–1, where every value would be clipped to 1.
    """

    def __init__(self, normalizer: FeatureNormalizer, names: Sequence[str], share=0.1, margin=0.25):
        self.normalizer, self.columns = normalizer, column_names(names)
        self.share, self.margin = share, margin
        c = normalizer.low.size
        self.n, self.outside = 0, np.zeros(c, np.int64)
        self.low, self.high = np.full(c, np.inf), np.full(c, -np.inf)

    def add(self, raw: np.ndarray) -> None:
        """Count the rows of raw (..., C) features, before :meth:`FeatureNormalizer.transform`."""
        raw = np.asarray(raw, dtype=np.float64).reshape(-1, self.normalizer.low.size)
        lo, hi = self.normalizer.low, self.normalizer.high
        pad = self.margin * np.maximum(hi - lo, 1e-12)
        self.outside += ((raw < lo - pad) | (raw > hi + pad)).sum(axis=0)
        self.n += len(raw)
        if len(raw):
            self.low = np.minimum(self.low, raw.min(axis=0))
            self.high = np.maximum(self.high, raw.max(axis=0))

    def merge(self, other: RangeCheck) -> None:
        """Add the counts of ``other`` (another part of the same scan)."""
        self.n += other.n
        self.outside += other.outside
        self.low = np.minimum(self.low, other.low)
        self.high = np.maximum(self.high, other.high)

    def messages(self) -> list[str]:
        """One line per column whose values fell outside the training range too often."""
        out = []
        for c, name in enumerate(self.columns):
            if self.n and self.outside[c] > self.share * self.n:
                out.append(
                    f"feature '{name}' ranges {self.low[c]:.4g} to {self.high[c]:.4g} but the "
                    f"model was trained on {self.normalizer.low[c]:.4g} to "
                    f"{self.normalizer.high[c]:.4g}: {100 * self.outside[c] / self.n:.0f}% of "
                    "the values it saw are outside and were clipped to that range"
                )
        return out
