"""Height fields h(u, v) of rough, cracked rock over a local plane, with colour and occlusion.

A :class:`Panel` is one rectangle of rock surface: a grid of heights along the panel normal, the
unbroken surface before the cracks were carved, the crack openings, an ambient-occlusion term
and an albedo (rock colour before lighting). Everything here works on whole grids at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import uniform_filter
from scipy.spatial import cKDTree

#: Channels of :attr:`Panel.fields`, in order.
FIELD_NAMES = ("h0", "openness", "ao", "alb_r", "alb_g", "alb_b", "grad_u", "grad_v")
F_H0, F_OPEN, F_AO, F_ALB, F_GU, F_GV = 0, 1, 2, 3, 6, 7


@dataclass
class CrackPath:
    """One polyline of a crack in panel coordinates (a main trace or one branch).

    Attributes:
        uv: Vertices, (K, 2) metres in the panel plane.
        widths: Opening width at each vertex, (K,) metres.
        depth_ratio: Depth of the groove as a multiple of its width.
        shape: Exponent of the groove profile (1 = V, large = U with steep walls).
    """

    uv: np.ndarray
    widths: np.ndarray
    depth_ratio: float
    shape: float


@dataclass
class Panel:
    """A rectangle of rock: heights, unbroken heights, crack openings, colour, and its pose.

    Attributes:
        origin: World position of (u, v, h) = (0, 0, 0), (3,) float64.
        axes: Columns e_u, e_v, e_n (outward normal, toward the scanner side), (3, 3).
        size: (width along u, height along v) in metres.
        cell: Grid spacing in metres; node (i, j) lies at (u, v) = (i, j) * cell.
        h: Carved surface height along e_n, (nu, nv) float32.
        fields: Per-node channels named in :data:`FIELD_NAMES`, (8, nu, nv) float32.
        instance: Crack id owning each node (0 = none), (nu, nv) int32.
        cracks: Per crack id, its polylines.
        joints: Depth of masonry's mortar joints at each node (None: no joints).
    """

    origin: np.ndarray
    axes: np.ndarray
    size: tuple[float, float]
    cell: float
    h: np.ndarray
    fields: np.ndarray
    instance: np.ndarray
    cracks: dict[int, list[CrackPath]] = field(default_factory=dict)
    joints: np.ndarray | None = None

    def to_world(self, uvh: np.ndarray) -> np.ndarray:
        """Panel coordinates (N, 3) to world coordinates (N, 3) float64."""
        return self.origin + np.asarray(uvh, dtype=np.float64) @ self.axes.T


def _bspline_matrix(
    n_fine: int, cell: float, wavelength: float
) -> tuple[sp.csr_matrix, np.ndarray]:
    """Sparse (n_fine, n_coarse) cubic B-spline weights from a lattice of pitch ``wavelength``."""
    x = np.arange(n_fine) * (cell / wavelength)
    i = np.floor(x).astype(np.int64)
    f = x - i
    w = np.stack(
        [
            (1 - f) ** 3 / 6,
            (3 * f**3 - 6 * f**2 + 4) / 6,
            (-3 * f**3 + 3 * f**2 + 3 * f + 1) / 6,
            f**3 / 6,
        ],
        axis=1,
    )
    cols = i[:, None] + np.arange(4)[None, :]
    rows = np.repeat(np.arange(n_fine), 4)
    mat = sp.csr_matrix((w.ravel(), (rows, cols.ravel())), shape=(n_fine, int(cols.max()) + 1))
    return mat, np.sqrt((w**2).sum(axis=1))


def value_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cell: float,
    wl_u: float,
    wl_v: float | None = None,
) -> np.ndarray:
    """Smooth random field of unit variance with feature size ``wl_u`` x ``wl_v`` metres.

    Gaussian values on a coarse lattice, interpolated by separable cubic B-splines (two sparse
    matrix products), then divided by the interpolation's own standard deviation.

    Returns:
        (nu, nv) float32.
    """
    wl_v = wl_u if wl_v is None else wl_v
    a, sa = _bspline_matrix(shape[0], cell, wl_u)
    b, sb = _bspline_matrix(shape[1], cell, wl_v)
    coarse = rng.standard_normal((a.shape[1], b.shape[1]))
    out = (b @ (a @ coarse).T).T
    out /= sa[:, None] * sb[None, :]
    return out.astype(np.float32)


def fractal_relief(
    rng: np.random.Generator,
    shape: tuple[int, int],
    cell: float,
    rms: float,
    wl_max: float,
    hurst: float = 0.85,
) -> np.ndarray:
    """Multi-octave relief: octaves from ``wl_max`` down to 3 cells, amplitude ~ wavelength^H."""
    out = np.zeros(shape, dtype=np.float32)
    wl = wl_max
    while wl >= 3 * cell:
        stretch = np.exp(rng.normal(0, 0.25))
        out += (rms * (wl / wl_max) ** hurst) * value_noise(
            rng, shape, cell, wl * stretch, wl / stretch
        )
        wl /= 2.0
    return out


def add_ledges(
    rng: np.random.Generator,
    h: np.ndarray,
    cell: float,
    n_ledges: int,
    step_range: tuple[float, float],
) -> None:
    """Raise half-planes with near-vertical risers: terraces with sharp concave inner corners."""
    nu, nv = h.shape
    u = (np.arange(nu, dtype=np.float32) * cell)[:, None]
    v = (np.arange(nv, dtype=np.float32) * cell)[None, :]
    size = np.array([nu * cell, nv * cell])
    for _ in range(n_ledges):
        angle = rng.normal(0.0, 0.35) + (np.pi / 2 if rng.random() < 0.25 else 0.0)
        normal = np.array([np.sin(angle), np.cos(angle)], dtype=np.float32)  # mostly along v
        centre = rng.uniform(0.15, 0.85, 2) * size
        s = (u - centre[0]) * normal[0] + (v - centre[1]) * normal[1]
        s = s + 0.04 * value_noise(rng, h.shape, cell, 0.4)
        height = rng.uniform(*step_range) * (1 if rng.random() < 0.6 else -1)
        ramp = rng.uniform(0.004, 0.02)
        h += height * np.clip(s / ramp, 0.0, 1.0)


def add_pits(
    rng: np.random.Generator,
    h: np.ndarray,
    cell: float,
    n_pits: int,
    radius_range: tuple[float, float],
) -> None:
    """Carve pits and vugs: elliptic hollows with steep walls and a sharp rim."""
    nu, nv = h.shape
    for _ in range(n_pits):
        r = float(np.exp(rng.uniform(*np.log(radius_range))))
        aspect = rng.uniform(1.0, 2.5)
        rot = rng.uniform(0, np.pi)
        cu, cv = rng.uniform(0, nu * cell), rng.uniform(0, nv * cell)
        depth = r * rng.uniform(0.6, 2.0)
        ext = r * aspect + 2 * cell
        i0, i1 = max(0, int((cu - ext) / cell)), min(nu, int((cu + ext) / cell) + 2)
        j0, j1 = max(0, int((cv - ext) / cell)), min(nv, int((cv + ext) / cell) + 2)
        if i0 >= i1 or j0 >= j1:
            continue
        du = (np.arange(i0, i1) * cell - cu)[:, None]
        dv = (np.arange(j0, j1) * cell - cv)[None, :]
        a = (du * np.cos(rot) + dv * np.sin(rot)) / (r * aspect)
        b = (-du * np.sin(rot) + dv * np.cos(rot)) / r
        q = a**2 + b**2
        hole = np.where(q < 1, depth * np.sqrt(np.clip(1 - q, 0, 1)) ** 0.6, 0.0)
        h[i0:i1, j0:j1] -= hole.astype(np.float32)


def random_trace(
    rng: np.random.Generator,
    start: np.ndarray,
    heading: float,
    length: float,
    size: np.ndarray,
    step: float,
) -> np.ndarray:
    """A curved polyline: a walk with smoothly wandering heading, stopped at the panel border.

    Returns:
        (K, 2) vertices, K >= 2.
    """
    n = max(2, int(length / step) + 1)
    kappa = np.zeros(n)
    drive = rng.normal(0, 1.2, n)  # curvature (1/m) driven by an AR(1) process
    for k in range(1, n):  # a short 1-D recursion over trace vertices, not over points
        kappa[k] = 0.97 * kappa[k - 1] + 0.25 * drive[k]
    theta = heading + np.cumsum(kappa * step)
    uv = start + np.cumsum(np.stack([np.cos(theta), np.sin(theta)], 1) * step, axis=0)
    uv = np.vstack([start, uv[:-1]])
    inside = np.all((uv >= 0.02) & (uv <= size - 0.02), axis=1)
    stop = int(np.argmin(inside)) if not inside.all() else n
    return uv[: max(stop, 2)]


def width_profile(
    rng: np.random.Generator, n: int, w_max: float, start_open: bool = False
) -> np.ndarray:
    """Opening widths along a trace: tapering to zero at the ends, wandering in between."""
    t = np.linspace(0.0, 1.0, n)
    if start_open:  # a branch leaves its parent open and tapers to its tip
        taper = (1 - t) ** 0.6
    else:
        taper = np.clip(np.sin(np.pi * t), 0, 1) ** 0.6
    knots = rng.uniform(0.45, 1.0, 6)
    wander = np.interp(t, np.linspace(0, 1, knots.size), knots)
    w = taper * wander
    return w * (w_max / max(float(w.max()), 1e-12))


def densify(uv: np.ndarray, widths: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline and its widths at arc-length spacing ``step``."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
    grid = np.linspace(0.0, s[-1], max(2, int(s[-1] / step) + 1))
    out = np.stack([np.interp(grid, s, uv[:, 0]), np.interp(grid, s, uv[:, 1])], axis=1)
    return out, np.interp(grid, s, widths)


def _nodes_near(
    uv: np.ndarray, reach: float, cell: float, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The grid nodes within ``reach`` of the vertices ``uv`` (a densified polyline): their
    indices (i, j), distance and nearest vertex."""
    lo = np.floor((uv.min(axis=0) - reach) / cell).astype(int)
    hi = np.ceil((uv.max(axis=0) + reach) / cell).astype(int) + 1
    i0, j0 = max(lo[0], 0), max(lo[1], 0)
    i1, j1 = min(hi[0], shape[0]), min(hi[1], shape[1])
    if i0 >= i1 or j0 >= j1:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0), empty
    iu, jv = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
    q = np.stack([iu.ravel() * cell, jv.ravel() * cell], axis=1)
    dist, idx = cKDTree(uv).query(q, distance_upper_bound=reach)
    found = np.isfinite(dist)
    return iu.ravel()[found], jv.ravel()[found], dist[found], idx[found]


def carve_crack(panel: Panel, crack_id: int, path: CrackPath, depth_cap: float) -> None:
    """Cut a groove along ``path`` into ``panel.h``; record openings and instance ids."""
    cell = panel.cell
    uv, w = densify(path.uv, path.widths, cell / 2)
    iu, jv, dist, idx = _nodes_near(uv, float(w.max()) / 2 + 3 * cell, cell, panel.h.shape)
    if iu.size == 0:
        return
    half = w[idx] / 2
    opening = (half - dist).astype(np.float32)
    fields = panel.fields
    np.maximum.at(fields[F_OPEN], (iu, jv), opening)
    inside = opening > 0
    iu, jv, dist, half = iu[inside], jv[inside], dist[inside], half[inside]
    depth = np.minimum(path.depth_ratio * 2 * half, depth_cap) * (1 - (dist / half) ** path.shape)
    target = fields[F_H0][iu, jv] - depth.astype(np.float32)
    deeper = target < panel.h[iu, jv]
    panel.h[iu[deeper], jv[deeper]] = target[deeper]
    panel.instance[iu[deeper], jv[deeper]] = crack_id


def occlusion(
    h: np.ndarray, cell: float, scales: tuple[float, ...] = (0.01, 0.04, 0.12)
) -> np.ndarray:
    """Ambient-occlusion factor in (0, 1]: dark where the surface lies below its neighbourhood.

    Concavity at each scale sigma is (mean height around - height) / sigma; the factor is
    0.25 + 0.75 exp(-0.8 * sum of positive parts): grooves, pits, inner ledge corners all darken.
    """
    dark = np.zeros_like(h)
    for sigma in scales:
        size = max(3, int(round(2 * sigma / cell)) | 1)
        smooth = uniform_filter(uniform_filter(h, size, mode="nearest"), size, mode="nearest")
        dark += np.clip((smooth - h) / sigma, 0, None)
    return (0.25 + 0.75 * np.exp(-0.8 * dark)).astype(np.float32)


#: Base rock colours (linear 0..1): tuff, sandstone, granite, basalt, shale.
ROCK_COLOURS = np.array(
    [
        [0.62, 0.50, 0.46],
        [0.72, 0.60, 0.44],
        [0.58, 0.57, 0.55],
        [0.40, 0.39, 0.37],
        [0.50, 0.47, 0.43],
    ]
)
LICHEN_COLOURS = np.array(
    [[0.70, 0.72, 0.58], [0.85, 0.55, 0.22], [0.86, 0.86, 0.82], [0.35, 0.40, 0.25]]
)
BAND_COLOURS = np.array([[0.62, 0.36, 0.24], [0.82, 0.79, 0.72], [0.32, 0.30, 0.30]])


def albedo(
    rng: np.random.Generator, shape: tuple[int, int], cell: float, dark_share: float
) -> np.ndarray:
    """Rock colour before lighting: base, mottling, mineral bands, lichen, stains, wet patches.

    Stains and wet patches (about ``dark_share`` of the area) are as dark as crack interiors and
    have no relief, so darkness alone does not find cracks.

    Returns:
        (3, nu, nv) float32 in (0, 1].
    """
    base = ROCK_COLOURS[rng.integers(len(ROCK_COLOURS))] * rng.uniform(0.9, 1.1, 3)
    out = np.empty((3,) + shape, dtype=np.float32)
    mottle = value_noise(rng, shape, cell, 0.3)
    fine = value_noise(rng, shape, cell, max(0.01, 4 * cell))
    for c in range(3):
        tint = value_noise(rng, shape, cell, 0.6)
        out[c] = base[c] * (1 + 0.10 * mottle + 0.04 * tint + 0.06 * fine)
    # mineral bands: stripes along a random direction, warped by noise
    angle = rng.uniform(0, np.pi)
    u = (np.arange(shape[0], dtype=np.float32) * cell)[:, None]
    v = (np.arange(shape[1], dtype=np.float32) * cell)[None, :]
    s = u * np.cos(angle) + v * np.sin(angle) + 0.08 * value_noise(rng, shape, cell, 0.5)
    period = rng.uniform(0.15, 0.6)
    band = np.clip((np.sin(2 * np.pi * s / period) - 0.6) / 0.4, 0, 1) * rng.uniform(0.2, 0.5)
    band_colour = BAND_COLOURS[rng.integers(len(BAND_COLOURS))]
    for c in range(3):
        out[c] = out[c] * (1 - band) + band_colour[c] * band
    # lichen blotches: speckled patches of one or two colours
    for colour in LICHEN_COLOURS[rng.permutation(len(LICHEN_COLOURS))[:2]]:
        blot = value_noise(rng, shape, cell, 0.06) + 0.5 * value_noise(rng, shape, cell, 0.015)
        cover = np.clip((blot - 1.5) / 0.5, 0, 1) * rng.uniform(0.3, 0.7)
        for c in range(3):
            out[c] = out[c] * (1 - cover) + colour[c] * cover
    _stains(rng, out, shape, cell, dark_share, (0.8, 0.93))
    return np.clip(out, 0.02, 1.0)


#: Base colours of cast concrete and shotcrete (linear 0..1): light grey, warm grey, dark grey.
CONCRETE_COLOURS = np.array([[0.66, 0.65, 0.62], [0.62, 0.58, 0.52], [0.47, 0.47, 0.46]])
#: Spray paint and markings: black, red, blue, white, yellow.
PAINT_COLOURS = np.array(
    [
        [0.06, 0.06, 0.07],
        [0.62, 0.10, 0.08],
        [0.12, 0.22, 0.55],
        [0.90, 0.90, 0.88],
        [0.85, 0.70, 0.10],
    ]
)
#: Mineral veins: dark (e.g. hornblende, oxide) and light (quartz, calcite).
VEIN_COLOURS = np.array([[0.12, 0.11, 0.10], [0.22, 0.16, 0.12], [0.88, 0.87, 0.84]])


def paint_traces(
    rng: np.random.Generator,
    alb: np.ndarray,
    cell: float,
    n: int,
    width_range: tuple[float, float],
    length_range: tuple[float, float],
    colours: np.ndarray,
) -> None:
    """Blend ``n`` curved strokes of colour into ``alb`` (3, nu, nv): veins, paint, markings.

    They change the colour only, not the relief, so a crack-dark line is not a crack."""
    nu, nv = alb.shape[1:]
    size = np.array([nu * cell, nv * cell])
    for _ in range(n):
        length = float(np.exp(rng.uniform(*np.log(length_range))))
        uv = random_trace(rng, rng.uniform(0.05, 0.95, 2) * size, rng.uniform(0, 2 * np.pi),
                          length, size, max(cell, 0.004))  # fmt: skip
        half = float(np.exp(rng.uniform(*np.log(width_range)))) / 2
        colour = colours[rng.integers(len(colours))]
        strength = rng.uniform(0.6, 0.95)
        dense = densify(uv, np.zeros(len(uv)), cell / 2)[0]
        iu, jv, dist, _ = _nodes_near(dense, half + 2 * cell, cell, (nu, nv))
        cover = np.clip((half - dist) / cell + 0.5, 0.0, 1.0) * strength
        hit = cover > 0
        iu, jv, cover = iu[hit], jv[hit], cover[hit].astype(np.float32)
        for c in range(3):
            alb[c, iu, jv] = alb[c, iu, jv] * (1 - cover) + colour[c] * cover


def concrete_albedo(
    rng: np.random.Generator, shape: tuple[int, int], cell: float, dark_share: float
) -> np.ndarray:
    """Concrete's colour before lighting: grey with form-work mottling, stains, wet patches and
    a few paint strokes. Returns (3, nu, nv) float32 in (0, 1]."""
    base = CONCRETE_COLOURS[rng.integers(len(CONCRETE_COLOURS))] * rng.uniform(0.92, 1.08, 3)
    out = np.empty((3,) + shape, dtype=np.float32)
    mottle = value_noise(rng, shape, cell, 0.2)
    fine = value_noise(rng, shape, cell, max(0.006, 3 * cell))
    for c in range(3):
        out[c] = base[c] * (1 + 0.06 * mottle + 0.05 * fine)
    _stains(rng, out, shape, cell, dark_share, (0.3, 0.75))
    paint_traces(rng, out, cell, int(rng.integers(0, 5)), (0.01, 0.05), (0.2, 1.2), PAINT_COLOURS)
    return np.clip(out, 0.02, 1.0)


def _stains(
    rng: np.random.Generator,
    out: np.ndarray,
    shape: tuple[int, int],
    cell: float,
    share: float,
    strength: tuple[float, float],
) -> None:
    """Darken ``out`` in place by stains and wet patches over about ``share`` of the area: no
    relief, streaking downwards, their darkest a ``strength`` (drawn in the range) darker."""
    field = value_noise(rng, shape, cell, 0.12, 0.35) + 0.4 * value_noise(rng, shape, cell, 0.03)
    cut = np.quantile(field[:: max(1, shape[0] // 200), :: max(1, shape[1] // 200)], 1 - share)
    wet = np.clip((field - cut) / 0.6, 0, 1) ** 0.7 * rng.uniform(*strength)
    out *= 1 - wet[None]


def mortar_joints(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Masonry's recessed mortar joints: a running-bond grid of blocks 0.2-0.45 m long and
    0.07-0.22 m high; returns each node's joint depth (0 on the blocks), (nu, nv) float32."""
    length, height = rng.uniform(0.2, 0.45), rng.uniform(0.07, 0.22)
    half = rng.uniform(0.004, 0.008)
    depth = rng.uniform(0.004, 0.015)
    u = (np.arange(shape[0], dtype=np.float64) * cell)[:, None]
    v = (np.arange(shape[1], dtype=np.float64) * cell)[None, :]
    row = np.floor(v / height)
    dv = np.abs(v - (row + 0.5) * height) - height / 2
    shifted = u + 0.5 * length * (row % 2)
    du = np.abs(shifted - (np.floor(shifted / length) + 0.5) * length) - length / 2
    gap = np.maximum(dv, du) + half  # > 0 inside a joint
    return (depth * np.clip(gap / cell + 0.5, 0.0, 1.0)).astype(np.float32)
