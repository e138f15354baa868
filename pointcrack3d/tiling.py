"""Voxel tiles with stride, Algorithm 1 down-sampling and back-mapping (paper §III-A).

A cloud is cut into cubes of side ``d`` whose minimum corners lie on a grid of step ``s``
(``s = d``: no overlap; ``s < d``: each point lies in up to ``ceil(d / s)**3`` cubes). The grid
is anchored at ``floor(min / s) * s``, a multiple of the stride, so a translated copy of the
cloud (augmentation, paper §IV-A) gets new cube alignments, and every difference is taken in
float64 relative to that anchor, so survey coordinates (x ~ 5e5, y ~ 7e6) keep their detail.

Cubes are half-open, ``[origin, origin + d)`` on every axis: a point exactly on a cube's
minimum face belongs to it, a point exactly on its maximum face belongs to the next cube. The
cube index along an axis is ``floor((x - anchor) / s)`` in float64, so a point within rounding
of a face goes to one side, always the same one, and never to neither: with any ``s <= d``
every point is a member of at least one tile.

Tiles are produced lazily, one slab of cubes (along the longest axis of the cloud) at a time,
as index arrays into the cloud; the cloud itself is never copied per tile.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numba
import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import TileConfig
from pointcrack3d.errors import BadInputError, ConfigError

#: Finest grid Algorithm 1 tries (cells per cube side) before giving up on separating points.
GRID_CAP = 4096

RngLike = np.random.Generator | int | None


@dataclass(frozen=True, eq=False)
class Tile:
    """One cube of the cloud, down-sampled to the network's ``n`` points.

    Attributes:
        origin: (3,) float64, the cube's minimum corner in the cloud's frame.
        sample: (n,) int64 indices into the cloud of the points fed to the network; all are
            real input points, repeated when the cube holds fewer than ``n`` distinct ones.
        members: (m,) int64 indices of every cloud point inside the cube.
        owner: (m,) int64, for each member its position 0..n-1 in ``sample`` of the sample
            point that stands for it (its cell's representative).
        n_real: Number of distinct indices in ``sample``.
    """

    origin: np.ndarray
    sample: np.ndarray
    members: np.ndarray
    owner: np.ndarray
    n_real: int


# --------------------------------------------------------------------------------------------
# Random numbers inside numba: splitmix64, seeded per tile from the caller's Generator so the
# result does not depend on the number of threads.

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_HASH = np.uint64(0x9E3779B97F4A7C15)
_S11 = np.uint64(11)
_S27 = np.uint64(27)
_S30 = np.uint64(30)
_S31 = np.uint64(31)
_S32 = np.uint64(32)
_INV53 = 1.0 / 9007199254740992.0


@numba.njit(cache=True)
def _next_u64(state: np.ndarray) -> np.uint64:
    state[0] = state[0] + _GAMMA
    z = state[0]
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@numba.njit(cache=True)
def _below(state: np.ndarray, k: int) -> int:
    """A uniform integer in [0, k)."""
    v = np.int64(np.float64(_next_u64(state) >> _S11) * _INV53 * k)
    return min(v, k - 1)


@numba.njit(cache=True, inline="always")
def _cell(pts: np.ndarray, i: int, inv: float, g: int) -> tuple[int, int, int, int]:
    """Grid cell (ix, iy, iz) of point i on a g^3 grid of cells 1/inv wide, and its key."""
    ix = min(max(int(pts[i, 0] * inv), 0), g - 1)
    iy = min(max(int(pts[i, 1] * inv), 0), g - 1)
    iz = min(max(int(pts[i, 2] * inv), 0), g - 1)
    return ix, iy, iz, (ix * g + iy) * g + iz


@numba.njit(cache=True)
def _find(tkeys: np.ndarray, key: int, mask: int) -> int:
    """Slot of ``key`` in an open-addressing table (-1 marks an empty slot)."""
    slot = np.int64(((np.uint64(key) * _HASH) >> _S32) & np.uint64(mask))
    while tkeys[slot] != -1 and tkeys[slot] != key:
        slot = (slot + 1) & mask
    return slot


@numba.njit(cache=True)
def _representatives(pts, group, n_groups, sample_out):
    """Per group, the member nearest the group mean (first one on ties)."""
    m = pts.shape[0]
    sums = np.zeros((n_groups, 3))
    counts = np.zeros(n_groups, np.int64)
    for i in range(m):
        g = group[i]
        counts[g] += 1
        for k in range(3):
            sums[g, k] += pts[i, k]
    best = np.full(n_groups, np.inf)
    for i in range(m):
        g = group[i]
        dist = 0.0
        for k in range(3):
            diff = pts[i, k] - sums[g, k] / counts[g]
            dist += diff * diff
        if dist < best[g]:
            best[g] = dist
            sample_out[g] = i


@numba.njit(cache=True)
def _pad(sample_out, n_groups, n, state):
    """Fill positions n_groups..n-1 with repeats of random earlier samples."""
    for j in range(n_groups, n):
        sample_out[j] = sample_out[_below(state, n_groups)]


@numba.njit(cache=True)
def _voxel_core(pts, size, n, seed, sample_out, owner_out):
    """Algorithm 1 on one cube's points ``pts`` (m, 3), local to the cube in [0, size).

    Writes (n,) local sample indices and (m,) owner positions; returns the number of distinct
    samples.
    """
    m = pts.shape[0]
    state = np.empty(1, np.uint64)
    state[0] = np.uint64(seed)
    if m < n:  # every point is its own sample; pad by repetition
        for i in range(m):
            sample_out[i] = i
            owner_out[i] = i
        _pad(sample_out, m, n, state)
        return m

    cap = 16
    while cap < 2 * m:
        cap *= 2
    mask = cap - 1
    tkeys = np.empty(cap, np.int64)
    tvals = np.empty(cap, np.int64)
    group = np.empty(m, np.int64)

    # Distinct positions: with fewer than n of them no grid can reach n occupied cells.
    tvals[:] = -1
    n_distinct = 0
    for i in range(m):
        h = hash((pts[i, 0], pts[i, 1], pts[i, 2])) & 0x3FFFFFFFFFFFFFFF
        slot = np.int64(((np.uint64(h) * _HASH) >> _S32) & np.uint64(mask))
        while True:
            j = tvals[slot]
            if j == -1:
                tvals[slot] = i
                group[i] = n_distinct
                n_distinct += 1
                break
            if pts[j, 0] == pts[i, 0] and pts[j, 1] == pts[i, 1] and pts[j, 2] == pts[i, 2]:
                group[i] = group[j]
                break
            slot = (slot + 1) & mask
    if n_distinct < n:
        for i in range(m):
            owner_out[i] = group[i]
        _representatives(pts, group, n_distinct, sample_out)
        _pad(sample_out, n_distinct, n, state)
        return n_distinct

    # grid = floor(cbrt(n)); grow it until at least n cells are occupied.
    g = int(round(n ** (1.0 / 3.0)))
    while g * g * g > n:
        g -= 1
    while (g + 1) * (g + 1) * (g + 1) <= n:
        g += 1
    g = max(g, 1)
    # Trial grids only count occupied cells, stopping as soon as the answer is known: n cells
    # reached (this grid is the one), or too few points left to reach n (grow the grid).
    while g < GRID_CAP:
        inv = g / size
        tkeys[:] = -1
        occ = 0
        for i in range(m):
            if occ + (m - i) < n:
                break
            ix, iy, iz, key = _cell(pts, i, inv, g)
            slot = _find(tkeys, key, mask)
            if tkeys[slot] == -1:
                tkeys[slot] = key
                occ += 1
                if occ >= n:
                    break
        if occ >= n:
            break
        g += 1
    # The chosen grid, in full: cell of every point, and the cell coordinates.
    cell = np.empty(m, np.int64)
    cx = np.empty(m, np.int64)
    cy = np.empty(m, np.int64)
    cz = np.empty(m, np.int64)
    inv = g / size
    tkeys[:] = -1
    occ = 0
    for i in range(m):
        ix, iy, iz, key = _cell(pts, i, inv, g)
        slot = _find(tkeys, key, mask)
        if tkeys[slot] == -1:
            tkeys[slot] = key
            tvals[slot] = occ
            cx[occ] = ix
            cy[occ] = iy
            cz[occ] = iz
            occ += 1
        cell[i] = tvals[slot]

    if occ < n:  # degenerate: points closer than size / GRID_CAP; keep one per cell, pad
        for i in range(m):
            owner_out[i] = cell[i]
        _representatives(pts, cell, occ, sample_out)
        _pad(sample_out, occ, n, state)
        return occ

    # Merge the surplus: pick occ - n cells at random, each joins a random occupied
    # 26-neighbour that was not picked (else the nearest unpicked cell).
    surplus = occ - n
    target = np.arange(occ)
    picked = np.zeros(occ, np.bool_)
    perm = np.arange(occ)
    for t in range(surplus):
        r = t + _below(state, occ - t)
        perm[t], perm[r] = perm[r], perm[t]
        picked[perm[t]] = True
    cand = np.empty(26, np.int64)
    for t in range(surplus):
        c = perm[t]
        nc = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    if dx == 0 and dy == 0 and dz == 0:
                        continue
                    ix = cx[c] + dx
                    iy = cy[c] + dy
                    iz = cz[c] + dz
                    if ix < 0 or iy < 0 or iz < 0 or ix >= g or iy >= g or iz >= g:
                        continue
                    slot = _find(tkeys, (ix * g + iy) * g + iz, mask)
                    if tkeys[slot] != -1 and not picked[tvals[slot]]:
                        cand[nc] = tvals[slot]
                        nc += 1
        if nc > 0:
            target[c] = cand[_below(state, nc)]
        else:
            best = -1
            best_d = 0
            for o in range(occ):
                if picked[o]:
                    continue
                d2 = (cx[o] - cx[c]) ** 2 + (cy[o] - cy[c]) ** 2 + (cz[o] - cz[c]) ** 2
                if best == -1 or d2 < best_d:
                    best = o
                    best_d = d2
            target[c] = best
    gid = np.empty(occ, np.int64)
    k = 0
    for c in range(occ):
        if not picked[c]:
            gid[c] = k
            k += 1
    for c in range(occ):
        if picked[c]:
            gid[c] = gid[target[c]]
    for i in range(m):
        group[i] = gid[cell[i]]
        owner_out[i] = group[i]
    _representatives(pts, group, n, sample_out)
    return n


@numba.njit(cache=True, parallel=True)
def _voxel_batch(q, flat, starts, origins, size, n, seeds, samples, owners, n_real):
    """Algorithm 1 on many tiles at once; tile t's members are ``flat[starts[t]:starts[t+1]]``."""
    for t in numba.prange(starts.shape[0] - 1):
        a = starts[t]
        m = starts[t + 1] - a
        pts = np.empty((m, 3))
        for i in range(m):
            for k in range(3):
                pts[i, k] = q[flat[a + i], k] - origins[t, k]
        n_real[t] = _voxel_core(pts, size, n, seeds[t], samples[t], owners[a : a + m])


def _generator(rng: RngLike) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _check_points(points: np.ndarray, n: int) -> np.ndarray:
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise BadInputError(None, f"points must have shape (m, 3) with m >= 1, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise BadInputError(None, "points contain NaN or infinite coordinates")
    if int(n) < 1:
        raise BadInputError(None, f"n must be at least 1, got {n}")
    return pts


def _local_cube(pts: np.ndarray, size: float | None) -> tuple[np.ndarray, float]:
    if size is not None:
        if not size > 0:
            raise BadInputError(None, f"size must be positive, got {size}")
        return pts, float(size)
    lo = pts.min(axis=0)
    side = float((pts.max(axis=0) - lo).max())
    return pts - lo, side if side > 0 else 1.0


def voxel_sample(
    points: np.ndarray, n: int, rng: RngLike = None, *, size: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 (modified voxel-grid sampling) on one cube's points (paper §III-A).

    ``grid = floor(cbrt(n))``; the grid grows by one until at least ``n`` of its ``grid**3``
    cells are occupied; ``occupied - n`` cells picked at random are each merged into a random
    occupied 26-neighbour that was not picked (the nearest unpicked cell when none is); each of
    the ``n`` groups is represented by its member nearest the group mean. Fewer than ``n``
    points (or distinct positions): each is its own sample and random ones are repeated.

    Args:
        points: (m, 3) coordinates; with ``size`` given, relative to the cube's minimum corner.
        n: Samples wanted.
        rng: Generator or seed of the random choices.
        size: Cube side; None uses the points' bounding cube.

    Returns:
        ``(sample, owner)``: (n,) int64 indices into ``points``, and (m,) int64 positions in
        ``sample`` of the point that stands for each input point.
    """
    pts, side = _local_cube(_check_points(points, n), size)
    sample = np.empty(int(n), np.int64)
    owner = np.empty(pts.shape[0], np.int64)
    seed = int(_generator(rng).integers(0, 2**63 - 1))
    _voxel_core(pts, side, int(n), seed, sample, owner)
    return sample, owner


def random_sample(points: np.ndarray, n: int, rng: RngLike = None) -> tuple[np.ndarray, np.ndarray]:
    """Uniform random sampling of ``n`` of one cube's points, the ablation of Algorithm 1.

    With ``m >= n`` points, ``n`` distinct ones are drawn and every point is owned by its
    nearest sample; with fewer, every point is its own sample and random ones are repeated.

    Args:
        points: (m, 3) coordinates.
        n: Samples wanted.
        rng: Generator or seed.

    Returns:
        ``(sample, owner)`` as for :func:`voxel_sample`.
    """
    from pykdtree.kdtree import KDTree

    pts = _check_points(points, n)
    gen = _generator(rng)
    m = pts.shape[0]
    if m < n:
        sample = np.concatenate([np.arange(m), gen.integers(0, m, n - m)]).astype(np.int64)
        return sample, np.arange(m, dtype=np.int64)
    sample = np.sort(gen.choice(m, size=int(n), replace=False)).astype(np.int64)
    local = pts - pts.min(axis=0)
    _, owner = KDTree(local[sample]).query(local, k=1)
    owner = owner.astype(np.int64)
    owner[sample] = np.arange(n)  # a sample owns itself even when it has an exact duplicate
    return sample, owner


# --------------------------------------------------------------------------------------------
# Tiling


def _axis_range(q: np.ndarray, d: float, s: float, c: int) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the first and last cube index along one axis (local coordinate ``q``)."""
    hi = np.floor(q / s).astype(np.int64)
    lo = np.floor((q - d) / s).astype(np.int64) + 1
    np.maximum(lo, hi - (c - 1), out=lo)
    np.minimum(lo, hi, out=lo)
    return lo, hi


def _stable_order(keys: np.ndarray) -> np.ndarray:
    """Stable argsort of non-negative int keys, as a radix sort when they fit in 16 bits."""
    if keys.size and int(keys.max()) < 65536:
        keys = keys.astype(np.uint16)
    return np.argsort(keys, kind="stable")


def _validated(xyz: np.ndarray, config: TileConfig, stride: float | None) -> tuple:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] == 0:
        raise BadInputError(None, f"xyz must have shape (N, 3) with N >= 1, got {xyz.shape}")
    if not np.isfinite(xyz).all():
        raise BadInputError(None, "xyz contains NaN or infinite coordinates")
    d = float(config.size)
    s = float(config.stride if stride is None else stride)
    if not d > 0:
        raise ConfigError(f"tile.size must be positive, got {d}")
    if not 0 < s <= d:
        raise ConfigError(f"tile stride must be in (0, size={d}], got {s}")
    if config.n_points < 1:
        raise ConfigError(f"tile.n_points must be at least 1, got {config.n_points}")
    if config.sampling not in ("voxel", "random"):
        raise ConfigError(f"tile.sampling must be 'voxel' or 'random', got {config.sampling!r}")
    return xyz, d, s


def iter_tiles(
    xyz: np.ndarray,
    config: TileConfig,
    *,
    rng: RngLike = None,
    for_training: bool = False,
    stride: float | None = None,
) -> Iterator[Tile]:
    """The occupied cubes of a cloud, each down-sampled to ``config.n_points`` (paper §III-A).

    Cubes of side ``config.size`` are slid with stride ``stride`` (default ``config.stride``)
    and are half-open (see the module docstring). Every non-empty cube is yielded for
    detection; with ``for_training`` cubes with fewer than ``config.min_points`` points are
    skipped, as the paper does. Tiles come lazily, one slab of cubes at a time.

    Args:
        xyz: (N, 3) float64 coordinates.
        config: Tile size, points per tile, stride and sampling method.
        rng: Generator or seed of the sampling's random choices.
        for_training: Skip cubes with fewer than ``config.min_points`` points.
        stride: Overrides ``config.stride`` (0 < stride <= size).

    Yields:
        :class:`Tile` objects, slab by slab along the cloud's longest axis.
    """
    xyz, d, s = _validated(xyz, config, stride)
    gen = _generator(rng)
    n = int(config.n_points)
    min_members = max(int(config.min_points), 1) if for_training else 1
    reach = max(int(math.ceil(d / s - 1e-9)), 1)  # most cubes per point per axis
    lo_xyz = xyz.min(axis=0)
    anchor = np.floor(lo_xyz / s) * s
    a = int(np.argmax(xyz.max(axis=0) - lo_xyz))
    b, c = [k for k in range(3) if k != a]

    j = np.floor((xyz[:, a] - anchor[a]) / s).astype(np.int64)
    j0 = int(j.min())
    j -= j0
    order = _stable_order(j)
    bounds = np.concatenate([[0], np.cumsum(np.bincount(j))])
    n_slabs = len(bounds) - 1
    del j
    for ka in range(1 - reach, n_slabs):
        first = bounds[max(ka, 0)]
        last = bounds[min(ka + reach, n_slabs)]
        if last <= first:
            continue
        cand = order[first:last]
        qa = xyz[cand, a] - anchor[a]
        lo_a, _ = _axis_range(qa, d, s, reach)
        slab = cand[lo_a <= ka + j0]
        if slab.size == 0:
            continue
        yield from _slab_tiles(
            xyz, slab, anchor, (a, b, c), ka + j0, d, s, n, reach, min_members, config.sampling, gen
        )


def _slab_tiles(xyz, slab, anchor, axes, ka, d, s, n, reach, min_members, sampling, gen):
    """The tiles of one slab of cubes (fixed cube index ``ka`` along axis ``axes[0]``)."""
    a, b, c = axes
    q = xyz[slab] - anchor
    lo_b, hi_b = _axis_range(q[:, b], d, s, reach)
    lo_c, hi_c = _axis_range(q[:, c], d, s, reach)
    nb = hi_b - lo_b + 1
    nc = hi_c - lo_c + 1
    reps = nb * nc
    if int(reps.max()) == 1:
        point = np.arange(slab.size)
        kb, kc = lo_b, lo_c
    else:
        point = np.repeat(np.arange(slab.size), reps)
        within = np.arange(point.size) - np.repeat(np.cumsum(reps) - reps, reps)
        kb = lo_b[point] + within // nc[point]
        kc = lo_c[point] + within % nc[point]
    kb0, kc0 = int(kb.min()), int(kc.min())
    width = int(kc.max()) - kc0 + 1
    key = (kb - kb0) * width + (kc - kc0)
    perm = _stable_order(key)
    key = key[perm]
    flat = point[perm]
    cuts = np.flatnonzero(np.diff(key)) + 1
    starts = np.concatenate([[0], cuts, [key.size]])
    sizes = np.diff(starts)
    keep = np.flatnonzero(sizes >= min_members)
    if keep.size == 0:
        return
    if keep.size < sizes.size:
        flat = np.concatenate([flat[starts[t] : starts[t + 1]] for t in keep])
        sizes = sizes[keep]
        starts = np.concatenate([[0], np.cumsum(sizes)])
    tile_keys = key[np.concatenate([[0], cuts])[keep]]
    cube = np.empty((keep.size, 3), np.int64)
    cube[:, a] = ka
    cube[:, b] = tile_keys // width + kb0
    cube[:, c] = tile_keys % width + kc0
    origins_local = cube * s
    members_all = slab[flat]
    n_tiles = keep.size
    if sampling == "voxel":
        samples = np.empty((n_tiles, n), np.int64)
        owners = np.empty(flat.size, np.int64)
        n_real = np.empty(n_tiles, np.int64)
        seeds = gen.integers(0, 2**63 - 1, n_tiles, dtype=np.int64)
        _voxel_batch(q, flat, starts, origins_local, d, n, seeds, samples, owners, n_real)
    for t in range(n_tiles):
        lo, hi = starts[t], starts[t + 1]
        members = members_all[lo:hi]
        if sampling == "voxel":
            sample = members[samples[t]]
            owner = owners[lo:hi]
            real = int(n_real[t])
        else:
            local, owner = random_sample(q[flat[lo:hi]] - origins_local[t], n, gen)
            sample = members[local]
            real = min(int(hi - lo), n)
        yield Tile(
            origin=anchor + origins_local[t],
            sample=sample,
            members=members,
            owner=owner,
            n_real=real,
        )


def tile_cloud(
    cloud: PointCloud,
    config: TileConfig,
    *,
    rng: RngLike = None,
    for_training: bool = False,
    stride: float | None = None,
) -> Iterator[Tile]:
    """:func:`iter_tiles` over a :class:`PointCloud`'s coordinates."""
    return iter_tiles(cloud.xyz, config, rng=rng, for_training=for_training, stride=stride)


def tile_coordinates(xyz: np.ndarray, tile: Tile, size: float) -> np.ndarray:
    """A tile's sample coordinates normalised to [0, 1] by the cube: ``(xyz - origin) / size``.

    The origin is subtracted in float64 before the float32 cast (survey coordinates work).

    Returns:
        (n, 3) float32 in [0, 1].
    """
    local = (np.asarray(xyz, dtype=np.float64)[tile.sample] - tile.origin) / float(size)
    return np.clip(local, 0.0, 1.0).astype(np.float32)
