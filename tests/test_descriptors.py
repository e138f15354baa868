"""Full-resolution shape descriptors: hand-made shapes, a slow reference, invariances."""

from __future__ import annotations

import numpy as np
import pytest
from pykdtree.kdtree import KDTree

from pointcrack3d.cloud import PointCloud
from pointcrack3d.descriptors import (
    DENSITY_K,
    DENSITY_NEIGHBOURS,
    DESCRIPTOR_NAMES,
    SCALES,
    LocalShape,
    local_descriptors,
)
from pointcrack3d.model import feature_channels
from pointcrack3d.tiling import FEATURE_COLUMNS, CloudFeatures, cloud_features

COL = {name: i for i, name in enumerate(DESCRIPTOR_NAMES)}


def _reference(xyz: np.ndarray) -> np.ndarray:
    """Each point on its own: numpy eigh on each neighbourhood, medians by sorting."""
    n = len(xyz)
    tree = KDTree(xyz)
    out = np.zeros((n, len(DESCRIPTOR_NAMES)))
    _, nb = tree.query(xyz, k=max(max(SCALES), DENSITY_NEIGHBOURS))
    d8, _ = tree.query(xyz, k=DENSITY_K + 1)
    log_d8 = np.log(d8[:, -1])
    for i in range(n):
        for s, k in enumerate(SCALES):
            pts = xyz[nb[i, :k]]
            centre = pts.mean(axis=0)
            evals, evecs = np.linalg.eigh(np.cov(pts.T, bias=True))
            total = evals.sum()
            out[i, 3 * s] = evals[0] / total
            out[i, 3 * s + 1] = (evals[2] - evals[1]) / evals[2]
            out[i, 3 * s + 2] = abs((xyz[i] - centre) @ evecs[:, 0]) / np.sqrt(total)
        around = np.sort(log_d8[nb[i, :DENSITY_NEIGHBOURS]])
        median = 0.5 * (around[DENSITY_NEIGHBOURS // 2 - 1] + around[DENSITY_NEIGHBOURS // 2])
        out[i, -1] = np.clip(log_d8[i] - median, -3, 3)
    return out


def _grid(nx: int, ny: int, step: float = 0.01) -> np.ndarray:
    u, v = np.meshgrid(np.arange(nx) * step, np.arange(ny) * step, indexing="ij")
    return np.column_stack([u.ravel(), v.ravel(), np.zeros(u.size)])


def test_matches_slow_reference_on_random_rock() -> None:
    rng = np.random.default_rng(3)
    xyz = rng.random((600, 3)) * [0.5, 0.4, 0.02]
    got = local_descriptors(xyz)
    assert got.shape == (600, len(DESCRIPTOR_NAMES)) and got.dtype == np.float32
    np.testing.assert_allclose(got, _reference(xyz), rtol=2e-5, atol=2e-6)


def test_plane_and_line_exact_values() -> None:
    rng = np.random.default_rng(0)
    plane = rng.random((400, 3)) * [1.0, 1.0, 0.0]
    tilt = np.array([[1, 0, 0], [0, 0.6, -0.8], [0, 0.8, 0.6]])
    d = local_descriptors(plane @ tilt.T + [5.0, -2.0, 1.0])
    for k in SCALES:
        np.testing.assert_allclose(d[:, COL[f"curvature_{k}"]], 0.0, atol=1e-6)
        np.testing.assert_allclose(d[:, COL[f"offset_{k}"]], 0.0, atol=1e-6)
    line = np.outer(np.arange(200) * 0.01, [0.6, 0.8, 0.0])
    d = local_descriptors(line)
    for k in SCALES:
        np.testing.assert_allclose(d[:, COL[f"linearity_{k}"]], 1.0, atol=1e-6)
        np.testing.assert_allclose(d[:, COL[f"curvature_{k}"]], 0.0, atol=1e-6)


def test_point_off_the_plane_has_its_offset() -> None:
    xyz = _grid(30, 30)
    centre = 15 * 30 + 15  # (0.15, 0.15, 0)
    xyz[centre, 2] = -0.004
    d = local_descriptors(xyz)
    for k in SCALES:
        assert d[centre, COL[f"offset_{k}"]] > 10 * np.median(d[:, COL[f"offset_{k}"]])


def test_density_sees_a_point_alone_in_a_hole() -> None:
    xyz = _grid(40, 40, 0.005)
    centre = np.array([0.1, 0.1, 0.0])
    gap = np.max(np.abs(xyz - centre), axis=1)
    xyz = xyz[(gap > 0.011) | (gap == 0)]  # a 5 x 5 hole with its centre point left
    d = local_descriptors(xyz)[:, COL["density"]]
    lone = int(np.argmin(np.abs(xyz - centre).sum(axis=1)))
    assert d[lone] > 0.3  # sparser than the points it is compared with
    far = np.max(np.abs(xyz - centre), axis=1) > 0.06
    inner = np.all((xyz[:, :2] > 0.03) & (xyz[:, :2] < 0.165), axis=1)
    np.testing.assert_allclose(d[far & inner], 0.0, atol=1e-6)  # a regular grid: no contrast


def test_rigid_motion_and_scale_invariance() -> None:
    rng = np.random.default_rng(5)
    xyz = rng.random((800, 3)) * [0.6, 0.5, 0.03]
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = 2.5 * xyz @ q.T + [512000.0, 7010000.0, 100.0]
    np.testing.assert_allclose(local_descriptors(moved), local_descriptors(xyz), atol=2e-4)


def test_lazy_rows_equal_the_full_computation() -> None:
    rng = np.random.default_rng(8)
    xyz = rng.random((3000, 3)) * [1.0, 1.0, 0.05]
    full = local_descriptors(xyz)
    shape = LocalShape(xyz)
    pick = rng.choice(3000, 300, replace=False)
    np.testing.assert_array_equal(shape.at(pick), full[pick])
    np.testing.assert_array_equal(shape.at(pick[::-1]), full[pick[::-1]])  # cached spacing
    np.testing.assert_array_equal(shape.at(np.arange(3000), chunk=257), full)


@pytest.mark.parametrize("n", [0, 1, 2, 5, 40])
def test_tiny_and_degenerate_clouds(n: int) -> None:
    xyz = np.random.default_rng(n).random((n, 3))
    d = local_descriptors(xyz)
    assert d.shape == (n, len(DESCRIPTOR_NAMES)) and np.all(np.isfinite(d))
    same = local_descriptors(np.ones((70, 3)))
    np.testing.assert_array_equal(same, 0.0)


def test_cloud_features_local_columns_and_channels() -> None:
    rng = np.random.default_rng(2)
    xyz = rng.random((500, 3)) * [0.5, 0.5, 0.02]
    cloud = PointCloud(xyz=xyz, intensity=rng.random(500).astype(np.float32))
    feats = cloud_features(cloud, ["intensity", "local"])
    assert feats.shape == (500, 1 + len(DESCRIPTOR_NAMES))
    np.testing.assert_array_equal(feats[:, 0], cloud.intensity)
    np.testing.assert_array_equal(feats[:, 1:], local_descriptors(xyz))
    pick = np.array([7, 3, 499, 3])
    source = CloudFeatures(cloud, ["intensity", "local"])
    np.testing.assert_array_equal(source.take(pick), feats[pick])
    assert FEATURE_COLUMNS["local"] == len(DESCRIPTOR_NAMES) == 7
    assert feature_channels(("rgb", "intensity", "local")) == 11
