"""Voxel tiles with stride and back-mapping (paper §III-A); each cube sampled by Algorithm 1.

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

import numpy as np

from pointcrack3d.bounds import bounds
from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import TileConfig
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.sampling import (  # noqa: F401 (voxel_sample, random_sample: re-exported)
    RngLike,
    _generator,
    _voxel_batch,
    random_sample,
    row_hashes,
    voxel_sample,
)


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


#: Most tiles along an axis that one point may lie in (the stride is at least size / this).
MAX_OVERLAP = 8
#: Most points per tile (bounds a batch's memory).
MAX_TILE_POINTS = 65536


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
    if not d / MAX_OVERLAP <= s <= d:
        raise ConfigError(
            f"tile stride must be in [size / {MAX_OVERLAP}, size] = [{d / MAX_OVERLAP:g}, {d:g}] "
            f"metres, got {s:g}"
        )
    if not 1 <= config.n_points <= MAX_TILE_POINTS:
        raise ConfigError(f"tile.n_points must be in 1..{MAX_TILE_POINTS}, got {config.n_points}")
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
    anchor: np.ndarray | None = None,
    cubes: tuple[np.ndarray, np.ndarray] | None = None,
    cube_seeds: bool = False,
    axis: int | None = None,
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
        anchor: (3,) grid anchor (default: ``floor(min / stride) * stride`` of ``xyz``); a
            block of a larger scan passes the scan's, so its cubes are the scan's cubes.
        cubes: ``(lo, hi)``, (3,) int each: only the cubes whose index on the grid
            (``floor((origin - anchor) / stride)``) lies in ``[lo, hi)`` are yielded.
        cube_seeds: Seed each cube's sampling from ``rng`` (an int) and the cube's index, so
            that a cube's samples do not depend on the other cubes of the cloud (detection by
            blocks gives the samples of the whole scan). Default: one draw from ``rng`` per
            cube, in the order the cubes come.
        axis: The axis the slabs are cut along (default: the cloud's longest); a block of a
            scan passes the scan's, so that each cube lists its points in the scan's order.

    Yields:
        :class:`Tile` objects, slab by slab along the cloud's longest axis.
    """
    xyz, d, s = _validated(xyz, config, stride)
    if cube_seeds and (isinstance(rng, bool) or not isinstance(rng, int | np.integer)):
        raise ConfigError(f"cube_seeds needs an int seed, got rng={rng!r}")
    gen = int(rng) if cube_seeds else _generator(rng)
    n = int(config.n_points)
    min_members = max(int(config.min_points), 1) if for_training else 1
    reach = max(int(math.ceil(d / s - 1e-9)), 1)  # most cubes per point per axis
    lo_xyz, hi_xyz = bounds(xyz)
    anchor = np.floor(lo_xyz / s) * s if anchor is None else np.asarray(anchor, np.float64)
    box = None if cubes is None else tuple(np.asarray(c, np.int64).reshape(3) for c in cubes)
    a = int(np.argmax(hi_xyz - lo_xyz)) if axis is None else int(axis)
    b, c = [k for k in range(3) if k != a]

    j = np.floor((xyz[:, a] - anchor[a]) / s).astype(np.int64)
    j0 = int(j.min())
    j -= j0
    order = _stable_order(j)
    edges = np.concatenate([[0], np.cumsum(np.bincount(j))])  # of each slab's run in order
    n_slabs = len(edges) - 1
    del j
    for ka in range(1 - reach, n_slabs):
        if box is not None and not box[0][a] <= ka + j0 < box[1][a]:
            continue
        first = edges[max(ka, 0)]
        last = edges[min(ka + reach, n_slabs)]
        if last <= first:
            continue
        cand = order[first:last]
        qa = xyz[cand, a] - anchor[a]
        lo_a, _ = _axis_range(qa, d, s, reach)
        slab = cand[lo_a <= ka + j0]
        if slab.size == 0:
            continue
        yield from _slab_tiles(
            xyz, slab, anchor, (a, b, c), ka + j0, d, s, n, reach, min_members, config.sampling,
            gen, box,
        )  # fmt: skip


def cube_seed_values(seed: int, cube: np.ndarray) -> np.ndarray:
    """(T,) int64 seeds of cubes (T, 3) on the grid: a hash of ``seed`` and the index."""
    bits = np.ascontiguousarray(cube, dtype=np.int64).view(np.uint64)
    h = row_hashes(bits, np.uint64(seed))
    return (h >> np.uint64(1)).astype(np.int64)


def _slab_tiles(xyz, slab, anchor, axes, ka, d, s, n, reach, min_members, sampling, gen, box):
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
    keep = sizes >= min_members
    if box is not None:
        kb_t = key[starts[:-1]] // width + kb0
        kc_t = key[starts[:-1]] % width + kc0
        keep &= (box[0][b] <= kb_t) & (kb_t < box[1][b]) & (box[0][c] <= kc_t) & (kc_t < box[1][c])
    keep = np.flatnonzero(keep)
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
    seeds = cube_seed_values(gen, cube) if isinstance(gen, int) else None
    if sampling == "voxel":
        samples = np.empty((n_tiles, n), np.int64)
        owners = np.empty(flat.size, np.int64)
        n_real = np.empty(n_tiles, np.int64)
        if seeds is None:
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
            draw = gen if seeds is None else np.random.default_rng(int(seeds[t]))
            local, owner = random_sample(q[flat[lo:hi]] - origins_local[t], n, draw)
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
