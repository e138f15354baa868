"""Fast point feature histograms (FPFH; Rusu et al., ICRA 2009), for the MPFH baseline.

For a point p with unit normal n_p and a neighbour q with normal n_q, d = (q - p) / |q - p|,
the Darboux frame u = n_p, v = u × d (normalised), w = u × v gives three angles:

    alpha = v · n_q,   phi = u · d,   theta = atan2(w · n_q, u · n_q)

(with p and q swapped when n_q makes the clearly smaller angle with the line, so the pair's
values do not depend on which point is the source). A point's SPFH is the histogram of each of the
three over its ``k`` nearest neighbours in :data:`BINS` bins (alpha and phi over [-1, 1],
theta over [-pi, pi]), each in per cent of its neighbours; its FPFH adds the SPFH of each
neighbour weighted by 1 / distance, over the neighbours, and scales each of the three
histograms to sum to 100 again.

Normals are the least-variance axis of each point's neighbourhood, turned to the side of the
whole cloud's least-variance axis (a scan sees a face from one side).
"""

from __future__ import annotations

import numba
import numpy as np

#: Bins of each of the three angle histograms.
BINS = 11
#: The ends of a pair swap only when the other end's normal is clearly closer to the line
#: (points of one neighbourhood share a normal: an exact tie, decided by rounding otherwise).
_TIE = 1e-9


def normals(xyz: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals from the neighbourhoods ``idx`` (N, k), oriented consistently."""
    nb = xyz[idx]  # (N, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    whole = xyz - xyz.mean(axis=0)
    axis = np.linalg.eigh(whole.T @ whole)[1][:, 0]
    n[n @ axis < 0] *= -1
    return np.ascontiguousarray(n)


@numba.njit(cache=True, inline="always")
def _cross(a0, a1, a2, b0, b1, b2):  # pragma: no cover - compiled
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(cache=True, inline="always")
def _direction(xyz, i, q):  # pragma: no cover - compiled
    """The unit vector from point i to point q, and their distance (0: the vector is 0)."""
    dx = xyz[q, 0] - xyz[i, 0]
    dy = xyz[q, 1] - xyz[i, 1]
    dz = xyz[q, 2] - xyz[i, 2]
    dist = np.sqrt(dx * dx + dy * dy + dz * dz)
    if dist == 0.0:
        return 0.0, 0.0, 0.0, 0.0
    return dx / dist, dy / dist, dz / dist, dist


@numba.njit(cache=True, inline="always")
def _bin(value, lo, hi, bins):  # pragma: no cover - compiled
    b = int((value - lo) / (hi - lo) * bins)
    return min(max(b, 0), bins - 1)


@numba.njit(cache=True, parallel=True)
def _spfh(xyz, nrm, idx, bins, out):  # pragma: no cover - compiled
    n, k = idx.shape
    for i in numba.prange(n):
        count = 0
        for j in range(k):
            q = idx[i, j]
            if q == i:
                continue
            dx, dy, dz, dist = _direction(xyz, i, q)
            if dist == 0.0:
                continue
            s = np.int64(i)
            t = np.int64(q)
            if (
                abs(nrm[q, 0] * dx + nrm[q, 1] * dy + nrm[q, 2] * dz)
                > abs(nrm[i, 0] * dx + nrm[i, 1] * dy + nrm[i, 2] * dz) + _TIE
            ):
                s = np.int64(q)
                t = np.int64(i)
                dx, dy, dz = -dx, -dy, -dz
            u0, u1, u2 = nrm[s, 0], nrm[s, 1], nrm[s, 2]
            v0, v1, v2 = _cross(u0, u1, u2, dx, dy, dz)
            vn = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            if vn == 0.0:
                continue
            v0 /= vn
            v1 /= vn
            v2 /= vn
            w0, w1, w2 = _cross(u0, u1, u2, v0, v1, v2)
            m0, m1, m2 = nrm[t, 0], nrm[t, 1], nrm[t, 2]
            alpha = v0 * m0 + v1 * m1 + v2 * m2
            phi = u0 * dx + u1 * dy + u2 * dz
            theta = np.arctan2(w0 * m0 + w1 * m1 + w2 * m2, u0 * m0 + u1 * m1 + u2 * m2)
            out[i, _bin(alpha, -1.0, 1.0, bins)] += 1.0
            out[i, bins + _bin(phi, -1.0, 1.0, bins)] += 1.0
            out[i, 2 * bins + _bin(theta, -np.pi, np.pi, bins)] += 1.0
            count += 1
        if count:
            for c in range(3 * bins):
                out[i, c] *= 100.0 / count


@numba.njit(cache=True, parallel=True)
def _fpfh(xyz, idx, spfh, bins, out):  # pragma: no cover - compiled
    n, k = idx.shape
    for i in numba.prange(n):
        for c in range(3 * bins):
            out[i, c] = spfh[i, c]
        for j in range(k):
            q = idx[i, j]
            if q == i:
                continue
            dist = _direction(xyz, i, q)[3]
            if dist == 0.0:
                continue
            wgt = 1.0 / dist
            for c in range(3 * bins):
                out[i, c] += spfh[q, c] * wgt / k
        for h in range(3):
            s = 0.0
            for c in range(h * bins, (h + 1) * bins):
                s += out[i, c]
            if s > 0:
                for c in range(h * bins, (h + 1) * bins):
                    out[i, c] *= 100.0 / s


def fpfh(xyz: np.ndarray, k: int = 16) -> np.ndarray:
    """(N, 3 * BINS) float32 FPFH of every point over its ``k`` nearest points (itself
    included), with normals from the same neighbourhoods."""
    from pykdtree.kdtree import KDTree

    xyz = np.asarray(xyz, dtype=np.float64)
    local = np.ascontiguousarray(xyz - xyz.min(axis=0))
    n = len(local)
    out = np.zeros((n, 3 * BINS))
    if n < 3:
        return out.astype(np.float32)
    k = min(k, n)
    _, idx = KDTree(local).query(local, k=k)
    idx = np.asarray(idx, np.int64).reshape(n, k)
    nrm = normals(local, idx)
    spfh = np.zeros((n, 3 * BINS))
    _spfh(local, nrm, idx, BINS, spfh)
    _fpfh(local, idx, spfh, BINS, out)
    return out.astype(np.float32)
