"""FPFH against a slow, obvious reference, and its invariances."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.baselines.fpfh import BINS, fpfh, normals


def _reference(xyz: np.ndarray, k: int) -> np.ndarray:
    local = xyz - xyz.min(axis=0)
    d = np.linalg.norm(local[:, None] - local[None], axis=2)
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    nrm = normals(local, idx)
    n = len(local)
    spfh = np.zeros((n, 3 * BINS))
    for i in range(n):
        count = 0
        for q in idx[i]:
            if q == i or d[i, q] == 0:
                continue
            line = (local[q] - local[i]) / d[i, q]
            s, t = (i, q) if abs(nrm[q] @ line) <= abs(nrm[i] @ line) + 1e-9 else (q, i)
            if s != i:
                line = -line
            u = nrm[s]
            v = np.cross(u, line)
            v /= np.linalg.norm(v)
            w = np.cross(u, v)
            values = (v @ nrm[t], u @ line, np.arctan2(w @ nrm[t], u @ nrm[t]))
            edges = zip(values, (-1, -1, -np.pi), (1, 1, np.pi), strict=True)
            for h, (value, lo, hi) in enumerate(edges):
                b = min(max(int((value - lo) / (hi - lo) * BINS), 0), BINS - 1)
                spfh[i, h * BINS + b] += 1
            count += 1
        spfh[i] *= 100 / count
    out = spfh.copy()
    for i in range(n):
        for q in idx[i]:
            if q != i:
                out[i] += spfh[q] / d[i, q] / k
    out = out.reshape(n, 3, BINS)
    return (out * 100 / out.sum(axis=2, keepdims=True)).reshape(n, -1)


@pytest.mark.parametrize("seed", [0, 1])
def test_fpfh_matches_the_reference(seed):
    rng = np.random.default_rng(seed)
    xyz = rng.random((120, 3)) * [1, 1, 0.05]
    np.testing.assert_allclose(fpfh(xyz, k=10), _reference(xyz, 10), rtol=1e-4, atol=1e-3)


def test_fpfh_histograms_and_invariance():
    rng = np.random.default_rng(3)
    xyz = rng.random((300, 3)) * [1, 1, 0.02]
    f = fpfh(xyz)
    np.testing.assert_allclose(f.reshape(-1, 3, BINS).sum(axis=2), 100, rtol=1e-4)
    np.testing.assert_allclose(fpfh(xyz + [5e5, 7e6, 10]), f, atol=1e-2)  # translation
    assert fpfh(xyz[:2]).shape == (2, 3 * BINS) and not fpfh(xyz[:2]).any()
