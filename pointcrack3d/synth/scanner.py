"""A terrestrial laser scanner: a spherical grid of rays cast onto height-field panels.

Rays are marched through each panel's height field (numba, one thread per ray block): steps of
``max(min_step, 0.4 * height above surface)`` until the ray drops below the surface, then
bisection. Crack interiors are therefore occluded and sparse exactly as line of sight makes them.
"""

from __future__ import annotations

import numba
import numpy as np

from pointcrack3d.synth.surface import Panel


@numba.njit(cache=True, inline="always")
def _bilinear(g, fu, fv):  # pragma: no cover - compiled
    nu, nv = g.shape
    i = min(max(int(np.floor(fu)), 0), nu - 2)
    j = min(max(int(np.floor(fv)), 0), nv - 2)
    a = min(max(fu - i, 0.0), 1.0)
    b = min(max(fv - j, 0.0), 1.0)
    return (g[i, j] * (1 - a) + g[i + 1, j] * a) * (1 - b) + (
        g[i, j + 1] * (1 - a) + g[i + 1, j + 1] * a
    ) * b


@numba.njit(parallel=True, cache=True)
def march_rays(h, cell, origin, dirs, t0, t1, min_step):  # pragma: no cover - compiled
    """First t at which each ray meets the height field ``h``; NaN where it misses."""
    n = dirs.shape[0]
    out = np.full(n, np.nan)
    for r in numba.prange(n):
        dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        t = t0[r]
        end = t1[r]
        f = (
            origin[2]
            + t * dz
            - _bilinear(h, (origin[0] + t * dx) / cell, (origin[1] + t * dy) / cell)
        )
        if f <= 0.0:
            out[r] = t
            continue
        while t < end:
            tn = min(t + max(min_step, 0.4 * f), end)
            fn = (
                origin[2]
                + tn * dz
                - _bilinear(h, (origin[0] + tn * dx) / cell, (origin[1] + tn * dy) / cell)
            )
            if fn <= 0.0:
                lo, hi = t, tn
                for _ in range(14):
                    mid = 0.5 * (lo + hi)
                    fm = (
                        origin[2]
                        + mid * dz
                        - _bilinear(h, (origin[0] + mid * dx) / cell, (origin[1] + mid * dy) / cell)
                    )
                    if fm > 0.0:
                        lo = mid
                    else:
                        hi = mid
                out[r] = 0.5 * (lo + hi)
                break
            t, f = tn, fn
    return out


@numba.njit(parallel=True, cache=True)
def sample_fields(fields, cell, uv):  # pragma: no cover - compiled
    """Bilinear samples of every channel of ``fields`` (C, nu, nv) at points ``uv`` (N, 2)."""
    n = uv.shape[0]
    c = fields.shape[0]
    out = np.empty((n, c), dtype=np.float32)
    for p in numba.prange(n):
        fu, fv = uv[p, 0] / cell, uv[p, 1] / cell
        for k in range(c):
            out[p, k] = _bilinear(fields[k], fu, fv)
    return out


def ray_grid(
    position: np.ndarray, corners: np.ndarray, step: float, full_circle: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth and elevation lines (radians) of a scan of ``corners`` (M, 3) from ``position``.

    ``full_circle`` scans every azimuth and up to the zenith (a scanner inside a tunnel).
    """
    rel = corners - position
    el = np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1]))
    if full_circle:
        az = np.arange(-np.pi, np.pi, step)
        elev = np.arange(el.min() - 2 * step, np.pi / 2 - step / 2, step)
        return az, elev
    centre = rel.mean(axis=0)
    az_c = np.arctan2(centre[1], centre[0])
    daz = (np.arctan2(rel[:, 1], rel[:, 0]) - az_c + np.pi) % (2 * np.pi) - np.pi
    az = az_c + np.arange(daz.min() - 2 * step, daz.max() + 2 * step, step)
    elev = np.arange(el.min() - 2 * step, min(el.max() + 2 * step, np.pi / 2), step)
    return az, elev


def directions(az: np.ndarray, elev: np.ndarray) -> np.ndarray:
    """Unit ray directions (len(elev) * len(az), 3), elevation-major."""
    ca, sa = np.cos(az)[None, :], np.sin(az)[None, :]
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    d = np.empty((elev.size, az.size, 3))
    d[..., 0] = ce * ca
    d[..., 1] = ce * sa
    d[..., 2] = se * np.ones_like(ca)
    return d.reshape(-1, 3)


def cast(
    panels: list[Panel], position: np.ndarray, dirs: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Cast rays from ``position`` along ``dirs`` (M, 3) onto the panels.

    Each ray goes to the panel whose base plane it crosses first inside the panel's rectangle.

    Returns:
        Per panel: (ray indices, hit distances t, hit points (n, 3) in panel coordinates).
    """
    best = np.full(dirs.shape[0], np.inf)
    owner = np.full(dirs.shape[0], -1)
    local = []
    for k, p in enumerate(panels):
        o = p.axes.T @ (position - p.origin)
        d = dirs @ p.axes
        local.append((o, d))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[:, 2]
        uv = o[:2] + t[:, None] * d[:, :2]
        ok = (d[:, 2] < -1e-6) & (o[2] > 0) & (t > 0)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= p.size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] <= p.size[1])
        take = ok & (t < best)
        best[take] = t[take]
        owner[take] = k
    out = []
    for k, p in enumerate(panels):
        o, d = local[k]
        idx = np.flatnonzero(owner == k)
        d = np.ascontiguousarray(d[idx])
        top, bottom = float(p.h.max()) + 1e-3, float(p.h.min()) - 1e-3
        t0 = np.maximum((o[2] - top) / -d[:, 2], 0.0)
        t1 = (o[2] - bottom) / -d[:, 2]
        # clip to the u, v extent of the grid (slab test)
        for axis, extent in ((0, (p.h.shape[0] - 1) * p.cell), (1, (p.h.shape[1] - 1) * p.cell)):
            with np.errstate(divide="ignore", invalid="ignore"):
                a = (0.0 - o[axis]) / d[:, axis]
                b = (extent - o[axis]) / d[:, axis]
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            still = d[:, axis] == 0
            lo[still], hi[still] = -np.inf, np.inf
            t0, t1 = np.maximum(t0, lo), np.minimum(t1, hi)
        live = t1 > t0
        idx, d, t0, t1 = idx[live], d[live], t0[live], t1[live]
        t = march_rays(p.h, p.cell, o, d, t0, t1, 0.5 * p.cell)
        hit = np.isfinite(t)
        idx, d, t = idx[hit], d[hit], t[hit]
        out.append((idx, t, o + t[:, None] * d))
    return out
