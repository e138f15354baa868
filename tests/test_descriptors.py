"""Full-resolution shape descriptors: hand-made shapes, a slow reference, invariances."""

from __future__ import annotations

import numpy as np
import pytest
from pykdtree.kdtree import KDTree

from pointcrack3d.cloud import PointCloud
from pointcrack3d.features import (
    DENSITY_K,
    DENSITY_NEIGHBOURS,
    DESCRIPTOR_NAMES,
    FEATURE_COLUMNS,
    SCALES,
    CloudFeatures,
    LocalShape,
    cloud_features,
    local_descriptors,
    thin_to_spacing,
)
from pointcrack3d.model import feature_channels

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
    thinned = CloudFeatures(cloud, ["intensity", "local"], descriptor_spacing=0.05)
    np.testing.assert_array_equal(thinned.take(pick)[:, 1:], local_descriptors(xyz, 0.05)[pick])
    assert not np.array_equal(thinned.take(pick), feats[pick])
    assert feature_channels(("rgb", "intensity", "local")) == 11


def test_thinning_keeps_one_point_per_occupied_cube() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.random((4000, 3)) * [0.2, 0.1, 0.05]
    xyz[-10:] = xyz[:10]  # repeated points
    kept = thin_to_spacing(xyz, 0.01)
    cubes = lambda i: {tuple(c) for c in np.floor((xyz[i] - xyz.min(0)) / 0.01).astype(int)}  # noqa: E731
    assert len(cubes(kept)) == kept.size and cubes(kept) == cubes(np.arange(4000))
    assert np.all(np.diff(kept) > 0)
    perm = rng.permutation(4000)  # the same points kept in any order
    again = perm[thin_to_spacing(xyz[perm], 0.01)]
    np.testing.assert_array_equal(np.unique(xyz[again], axis=0), np.unique(xyz[kept], axis=0))
    # Hand-made: two points in one 1 cm cube and one in the next; the choice is one of the two.
    two = np.array([[0.001, 0.0, 0.0], [0.009, 0.0, 0.0], [0.015, 0.0, 0.0]])
    got = thin_to_spacing(two, 0.01).tolist()
    assert got in ([0, 2], [1, 2]) and thin_to_spacing(two[[1, 0, 2]], 0.01).tolist() != got
    assert thin_to_spacing(two, 1e-4).tolist() == [0, 1, 2]  # one point per cube: all
    assert thin_to_spacing(np.zeros((0, 3)), 0.01).size == 0
    # A survey 20 km wide at 1 mm cubes (2e7 cubes a side): cubes told apart along every axis.
    wide = np.array([[0.0, 0.0, 0.0], [2e4, 2e4, 2e4], [2e4, 2e4, 2e4 + 2e-4], [2e4, 0.0, 2e4]])
    assert thin_to_spacing(wide, 0.001).tolist() in ([0, 1, 3], [0, 2, 3])


def _rough_plane(step: float, rng: np.random.Generator) -> np.ndarray:
    """A 0.4 m square sampled every ``step`` with 0.5 mm of scanner noise along z."""
    xyz = _grid(int(0.4 / step), int(0.4 / step), step)
    xyz[:, :2] += rng.uniform(-0.3, 0.3, (len(xyz), 2)) * step
    xyz[:, 2] = rng.normal(0.0, 0.0005, len(xyz))
    return xyz


def test_spacing_describes_a_denser_scan_at_the_same_scale() -> None:
    rng = np.random.default_rng(4)
    sparse, dense = _rough_plane(0.004, rng), _rough_plane(0.0016, rng)
    inner = lambda xyz: np.all((xyz[:, :2] > 0.05) & (xyz[:, :2] < 0.35), axis=1)  # noqa: E731
    col = COL["curvature_16"]
    want = np.median(local_descriptors(sparse)[inner(sparse), col])
    full = np.median(local_descriptors(dense)[inner(dense), col])
    pooled = np.median(local_descriptors(dense, spacing=0.004)[inner(dense), col])
    # The same noise looks rougher among 16 points 1.6 mm apart than 4 mm apart; with
    # neighbours drawn one per 4 mm cube the dense scan looks like the sparse one.
    assert full > 2 * want
    assert abs(pooled - want) < 0.25 * want
    # A scan sparser than the spacing is left nearly as it is.
    same = local_descriptors(sparse, spacing=0.001)
    np.testing.assert_array_equal(same, local_descriptors(sparse))


def test_spacing_descriptors_do_not_depend_on_point_order() -> None:
    rng = np.random.default_rng(6)
    xyz = rng.random((3000, 3)) * [0.5, 0.5, 0.01]
    perm = rng.permutation(3000)
    got = local_descriptors(xyz, spacing=0.02)
    np.testing.assert_array_equal(local_descriptors(xyz[perm], spacing=0.02), got[perm])
    shape = LocalShape(xyz, spacing=0.02)
    assert shape.n == 3000 and shape.n_pool == thin_to_spacing(xyz, 0.02).size < 3000
    np.testing.assert_array_equal(shape.at(perm[:100]), got[perm[:100]])
    with pytest.raises(ValueError, match="spacing"):
        LocalShape(xyz, spacing=0.0)


def test_descriptors_of_a_part_equal_the_whole_despite_tied_neighbours():
    """On a millimetre grid many neighbours tie in distance; ties go to the lower index, so a
    part of the cloud (as a block of a scan) gives the whole cloud's descriptors."""
    g = np.arange(0, 0.3, 0.004)
    x, y = np.meshgrid(g, g, indexing="ij")
    xyz = np.column_stack([x.ravel(), y.ravel(), 0.001 * ((x + y).ravel() * 1000 % 3)])
    lo = xyz.min(axis=0)
    whole = LocalShape(xyz)
    part = np.flatnonzero(xyz[:, 0] < 0.2)
    inside = np.flatnonzero(xyz[part, 0] < 0.1)
    got = LocalShape(xyz[part], None, origin=lo).at(inside)
    np.testing.assert_array_equal(got, whole.at(part[inside]))


def test_points_asked_for_again_and_in_parts_get_the_same_rows() -> None:
    rng = np.random.default_rng(12)
    xyz = rng.random((900, 3)) * [0.6, 0.5, 0.03]
    whole = local_descriptors(xyz)
    shape = LocalShape(xyz)
    for _ in range(4):  # repeats within a call and across calls (the spacing is cached)
        index = rng.integers(0, len(xyz), int(rng.integers(1, 400)))
        np.testing.assert_array_equal(
            shape.at(index, chunk=int(rng.integers(1, 200))), whole[index]
        )
    assert np.isfinite(shape._log_spacing[~np.isnan(shape._log_spacing)]).all()


@pytest.mark.parametrize("case", ["rounded", "thinned", "small"])
def test_spacing_from_the_neighbour_lists_equals_the_tree_s(case, monkeypatch) -> None:
    import pointcrack3d.features as features

    rng = np.random.default_rng({"rounded": 1, "thinned": 2, "small": 3}[case])
    n = 40 if case == "small" else 3000
    xyz = rng.random((n, 3)) * [0.8, 0.6, 0.02]
    if case == "rounded":  # to the millimetre: many equal distances
        xyz = np.round(xyz, 3)
    spacing = 0.02 if case == "thinned" else None
    index = rng.integers(0, n, 2 * n)
    got = LocalShape(xyz, spacing).at(index, chunk=500)

    found = []

    def counted(pool, idx, dist, k_nb, k_own, known, whole, slot, out):
        kernel(pool, idx, dist, k_nb, k_own, known, whole, slot, out)
        found.append((np.count_nonzero(~np.isnan(out)), np.count_nonzero(np.isnan(known))))

    def nothing_known(pool, idx, dist, k_nb, k_own, known, whole, slot, out):
        out[:] = np.nan

    kernel = features._spacing_in_sets
    monkeypatch.setattr(features, "_spacing_in_sets", counted)
    LocalShape(xyz, spacing).at(index[:500])
    assert found[0][0] >= 0.5 * min(found[0][1], 500 * DENSITY_NEIGHBOURS)  # most from the lists
    monkeypatch.setattr(features, "_spacing_in_sets", nothing_known)
    np.testing.assert_array_equal(got, LocalShape(xyz, spacing).at(index, chunk=500))


@pytest.mark.parametrize("seed", range(4))
def test_each_unknown_spacing_is_looked_for_on_one_list_the_widest(seed) -> None:
    from pointcrack3d.features import _owners

    rng = np.random.default_rng(seed)
    n_pool, m, k, k_nb = 300, 200, 12, 5
    idx = np.array([rng.choice(n_pool, k, replace=False) for _ in range(m)])
    dist = np.sort(rng.random((m, k)), axis=1)
    dist[: m // 4, -1] = dist[: m // 4, 0]  # lists whose neighbours reach no farther: none own
    known = np.where(rng.random(n_pool) < 0.3, 1.0, np.nan)
    slot = np.full(n_pool, -1, dtype=np.int32)
    own = np.ones((m, k_nb), dtype=bool)
    _owners(idx, dist, k_nb, known, bool(seed == 3), slot, own)
    assert (slot == -1).all()  # the scratch is left as it was
    reach = np.inf if seed == 3 else dist[:, -1:] * (1 - 1e-12) - dist[:, :k_nb] * (1 + 1e-12)
    reach = np.broadcast_to(reach, (m, k_nb))
    for p in range(n_pool):
        places = np.argwhere(idx[:, :k_nb] == p)
        owned = [tuple(x) for x in places if own[tuple(x)]]
        open_ = [tuple(x) for x in places if reach[tuple(x)] > 0]
        if not np.isnan(known[p]) or not open_:
            assert owned == []
            continue
        assert len(owned) == 1
        widest = max(reach[x] for x in open_)
        first = min(x for x in open_ if reach[x] == widest)  # the first of equals, row-major
        assert owned[0] == first
