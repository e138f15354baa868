"""Colour and intensity contrast to the nearest points: exact values, parts equal the whole."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.features import (
    CONTRAST_K,
    CloudFeatures,
    channels,
    cloud_features,
    column_names,
    robust_scale,
    scan_statistics,
)
from pointcrack3d.model import feature_channels


def _line(n: int = 200, dark: int = 100) -> PointCloud:
    xyz = np.column_stack([np.arange(n) * 0.01, np.zeros(n), np.zeros(n)])
    intensity = np.ones(n, np.float32)
    intensity[dark] = 0.0
    return PointCloud(xyz=xyz, intensity=intensity)


def test_one_dark_point_on_a_line_exact_values() -> None:
    """A point of intensity 0 among 1s: its k nearest (itself included) average (k - 1) / k,
    so its contrast is -(k - 1) / k; a point whose neighbours all are 1 has 0."""
    cloud = _line()
    feats = cloud_features(cloud, ["intensity", "intensity_contrast"])
    assert feats.shape == (200, 1 + len(CONTRAST_K))
    for j, k in enumerate(CONTRAST_K):
        assert feats[100, 1 + j] == pytest.approx(-(k - 1) / k)
        assert feats[100 + k, 1 + j] == pytest.approx(0.0, abs=1e-7)  # the dark point too far
        assert feats[101, 1 + j] == pytest.approx(1 / k)  # one dark among its k


def test_a_cloud_smaller_than_a_neighbourhood_uses_all_its_points() -> None:
    cloud = _line(n=20, dark=0)
    feats = cloud_features(cloud, ["intensity_contrast"])
    assert feats[0, 0] == pytest.approx(-15 / 16)
    assert feats[0, 1] == pytest.approx(-19 / 20)  # 64 asked for, 20 there
    assert cloud_features(_line(n=1, dark=0), ["intensity_contrast"]).tolist() == [[0.0, 0.0]]


def test_contrast_is_of_the_scaled_values() -> None:
    rng = np.random.default_rng(4)
    xyz = rng.random((400, 3))
    rgb = rng.integers(0, 256, (400, 3)).astype(np.uint8)
    cloud = PointCloud(xyz=xyz, rgb=rgb)
    got = cloud_features(cloud, ["rgb", "rgb_contrast"], scan_scaling="robust")
    scaled = robust_scale(rgb)
    np.testing.assert_allclose(got[:, :3], scaled)
    from pykdtree.kdtree import KDTree

    _, idx = KDTree(xyz - xyz.min(axis=0)).query(xyz - xyz.min(axis=0), k=max(CONTRAST_K))
    for j, k in enumerate(CONTRAST_K):
        want = scaled - scaled[idx[:, :k]].mean(axis=1)
        np.testing.assert_allclose(got[:, 3 + 3 * j : 6 + 3 * j], want, atol=1e-6)
    # with the shape descriptors the contrast shares their k-d tree: the same columns
    shared = cloud_features(cloud, ["rgb", "local", "rgb_contrast"], scan_scaling="robust")
    np.testing.assert_array_equal(shared[:, -6:], got[:, 3:])


def test_a_part_of_the_cloud_gives_the_whole_s_contrast_despite_ties() -> None:
    """On a millimetre grid the neighbours tie in distance; ties go to the lower index, so a
    part of the scan (a block with its halo) with the scan's origin and statistics agrees."""
    g = np.arange(0, 0.3, 0.004)
    x, y = np.meshgrid(g, g, indexing="ij")
    xyz = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    rgb = (np.arange(len(xyz))[:, None] * [7, 11, 13] % 256).astype(np.uint8)
    cloud = PointCloud(xyz=xyz, rgb=rgb, intensity=rgb[:, 0].astype(np.float32))
    names = ["rgb_contrast", "intensity_contrast", "rgb"]
    whole = CloudFeatures(cloud, names, scan_scaling="robust")
    part = np.flatnonzero(xyz[:, 0] < 0.2)
    inside = np.flatnonzero(xyz[part, 0] < 0.1)
    block = CloudFeatures(
        cloud.subset(part), names, scan_scaling="robust",
        scan_stats=scan_statistics(cloud, names), origin=xyz.min(axis=0),
    )  # fmt: skip
    np.testing.assert_array_equal(block.take(inside), whole.take(part[inside]))
    np.testing.assert_array_equal(whole.take(part[inside], chunk=7), whole.take(part[inside]))
    # points asked for again (a tile padded by repeats) get the same rows
    again = np.r_[part[inside], part[inside][::-3]]
    np.testing.assert_array_equal(whole.take(again, chunk=7), whole.take(part[inside])[
        np.r_[np.arange(inside.size), np.arange(inside.size)[::-3]]])  # fmt: skip


def test_names_channels_and_a_missing_channel() -> None:
    names = ["rgb", "intensity_contrast", "local", "rgb_contrast"]
    assert channels(names) == ("rgb", "intensity")
    cols = column_names(["rgb_contrast", "intensity_contrast"])
    assert cols[:3] == ["red_contrast_16", "green_contrast_16", "blue_contrast_16"]
    assert cols[-2:] == ["intensity_contrast_16", "intensity_contrast_64"]
    assert len(cols) == feature_channels(["rgb_contrast", "intensity_contrast"]) == 8
    cloud = PointCloud(xyz=np.zeros((3, 3)), meta={"path": "scan.ply"})
    with pytest.raises(BadInputError, match="scan.ply.*needs feature 'rgb'"):
        CloudFeatures(cloud, ["rgb_contrast"])
