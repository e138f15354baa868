"""Algorithm 1 of the paper (§III-A): one cube's points brought to exactly n samples.

:func:`voxel_sample` is the modified voxel-grid down-sampling: a grid is refined until at least
n cells are occupied, one representative is kept per cell, and the result is padded with
repeats to exactly n; every input point is mapped to the sample that stands for it (its
"owner"), which is what back-mapping (merge) needs. :func:`random_sample` is the ablation.
The numba kernels run many cubes at once (:func:`_voxel_batch`), seeded per cube, so the
result does not depend on the number of threads; each cube's points are taken in an order of
their coordinates' hash, so it does not depend on the order of the points either.
"""

from __future__ import annotations

import numba
import numpy as np

from pointcrack3d.errors import BadInputError

#: Finest grid Algorithm 1 tries (cells per cube side) before giving up on separating points.
GRID_CAP = 4096
#: Most cells of a trial grid counted in a flat array rather than the hash table.
DENSE_TRIAL = 1 << 22

RngLike = np.random.Generator | int | None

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
_NEG_ZERO = np.uint64(1 << 63)  # the bits of -0.0


@numba.njit(cache=True, inline="always")
def _mix(z):
    """splitmix64's finaliser of one uint64 (wrapping arithmetic)."""
    z = z + _GAMMA
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@numba.njit(cache=True, nogil=True, inline="always")
def _chain(seed, a, b, c):  # pragma: no cover - compiled
    """Three uint64 chained through :func:`_mix` from ``seed``."""
    return _mix(_mix(_mix(seed ^ a) ^ b) ^ c)


@numba.njit(cache=True)
def row_hashes(bits: np.ndarray, seed: np.uint64) -> np.ndarray:  # pragma: no cover - compiled
    """(m,) uint64 hash of each row of (m, 3) uint64 ``bits`` (coordinates' or indices' bit
    patterns), chained through :func:`_mix` from ``seed``."""
    out = np.empty(bits.shape[0], np.uint64)
    for i in range(bits.shape[0]):
        out[i] = _chain(seed, bits[i, 0], bits[i, 1], bits[i, 2])
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _unsigned_zero(b):  # pragma: no cover - compiled
    """The bits of a float64, those of -0.0 as 0.0's."""
    return np.uint64(0) if b == _NEG_ZERO else b


@numba.njit(cache=True, nogil=True, inline="always")
def _point_hash(bits, r, seed):  # pragma: no cover - compiled
    """:func:`row_hashes` of row ``r`` of (n, 3) float64 coordinates' ``bits``, -0.0 as 0.0."""
    return _chain(seed, _unsigned_zero(bits[r, 0]), _unsigned_zero(bits[r, 1]),
                  _unsigned_zero(bits[r, 2]))  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _hashes_at(bits, rows, seed):  # pragma: no cover - compiled
    out = np.empty(rows.shape[0], np.uint64)
    for k in range(rows.shape[0]):
        out[k] = _point_hash(bits, rows[k], seed)
    return out


@numba.njit(cache=True, nogil=True)
def _hashes_all(bits, seed):  # pragma: no cover - compiled
    out = np.empty(bits.shape[0], np.uint64)
    for r in range(bits.shape[0]):
        out[r] = _point_hash(bits, r, seed)
    return out


def coordinate_hashes(xyz: np.ndarray, rows: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    """(m,) uint64 :func:`row_hashes` of the points' (m, 3) coordinates (float64 bits; -0.0
    hashes as 0.0), or of their rows ``rows`` only: a pseudo-random key per point that depends
    on where it lies, not on the order the points come in."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"coordinates must have shape (m, 3), got {xyz.shape}")
    bits = xyz.view(np.uint64)
    if rows is None:
        return _hashes_all(bits, np.uint64(seed))
    return _hashes_at(bits, np.asarray(rows, dtype=np.int64), np.uint64(seed))


def hash_bound(want: int, n: int) -> np.uint64 | None:
    """The hash below which each of ``n`` points (hashed by :func:`coordinate_hashes`) is
    kept so that about ``want`` are, each with chance want / n and the same ones whatever
    their order; None when ``n`` is at most ``want`` (keep all)."""
    return None if n <= want else np.uint64((want << 64) // n)


@numba.njit(cache=True)
def _next_u64(state: np.ndarray) -> np.uint64:
    z = _mix(state[0])
    state[0] = state[0] + _GAMMA
    return z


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
    # reached (this grid is the one), or too few points left to reach n (grow the grid). A
    # trial grid of up to DENSE_TRIAL cells marks them in a flat array (in cache), a larger
    # one in the hash table.
    seen = np.zeros(0, np.bool_)
    while g < GRID_CAP:
        inv = g / size
        dense = g * g * g <= DENSE_TRIAL
        if dense and seen.size < g * g * g:
            seen = np.zeros(g * g * g, np.bool_)
        elif dense:
            seen[: g * g * g] = False
        else:
            tkeys[:] = -1
        occ = 0
        for i in range(m):
            if occ + (m - i) < n:
                break
            ix, iy, iz, key = _cell(pts, i, inv, g)
            if dense:
                if seen[key]:
                    continue
                seen[key] = True
            else:
                slot = _find(tkeys, key, mask)
                if tkeys[slot] != -1:
                    continue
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


@numba.njit(cache=True)
def _by_hash(pts: np.ndarray) -> np.ndarray:
    """An order of C-contiguous ``pts`` (m, 3) that depends on the points alone: by their
    :func:`coordinate_hashes`, equal points (and, far rarer than a scan has points, equal
    hashes) in their order."""
    return np.argsort(_hashes_all(pts.view(np.uint64), np.uint64(0)), kind="mergesort")


@numba.njit(cache=True)
def _voxel_sorted(pts, size, n, seed, sample_out, owner_out):
    """:func:`_voxel_core` on ``pts`` taken in :func:`_by_hash` order, its indices and owners
    given back in the order of ``pts``: the samples depend on the points, not on the order
    they come in (only equal points keep theirs)."""
    order = _by_hash(pts)
    sample = np.empty(sample_out.shape[0], np.int64)
    owner = np.empty(order.shape[0], np.int64)
    n_real = _voxel_core(pts[order], size, n, seed, sample, owner)
    for j in range(sample.shape[0]):
        sample_out[j] = order[sample[j]]
    for i in range(order.shape[0]):
        owner_out[order[i]] = owner[i]
    return n_real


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
        n_real[t] = _voxel_sorted(pts, size, n, seeds[t], samples[t], owners[a : a + m])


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
    _voxel_sorted(pts, side, int(n), seed, sample, owner)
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
