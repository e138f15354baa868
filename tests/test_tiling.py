"""Tiling, Algorithm 1 sampling, normalisation and augmentation (paper §III-A, §IV-A)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import TileConfig
from pointcrack3d.dataset import augment_offsets, jitter
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.features import FeatureNormalizer, cloud_features
from pointcrack3d.tiling import iter_tiles, random_sample, tile_coordinates, voxel_sample


def _grid_of(points: np.ndarray, n: int, size: float) -> tuple[int, np.ndarray]:
    """Slow reference of Algorithm 1's grid search: first g >= floor(cbrt(n)) with >= n cells."""
    g = int(math.floor(n ** (1 / 3) + 1e-9))
    while True:
        cells = np.clip(np.floor(points * (g / size)).astype(int), 0, g - 1)
        keys = (cells[:, 0] * g + cells[:, 1]) * g + cells[:, 2]
        if np.unique(keys).size >= n:
            return g, keys
        g += 1


def _check_sample(points, n, sample, owner):
    m = len(points)
    assert sample.shape == (n,) and sample.dtype == np.int64
    assert owner.shape == (m,) and owner.dtype == np.int64
    assert sample.min() >= 0 and sample.max() < m
    assert owner.min() >= 0 and owner.max() < n
    # a sample point stands for itself (a repeated one through its first position)
    np.testing.assert_array_equal(sample[owner[sample]], sample)


# --- Algorithm 1 ------------------------------------------------------------------------------


def test_voxel_sample_hand_made_cells_pick_point_nearest_mean():
    # n = 8: grid 2 over a unit cube; each cell holds three points on its diagonal, the middle
    # one is nearest the cell mean.
    base = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.35, 0.35, 0.35]])
    corners = np.array([[i, j, k] for i in (0, 0.5) for j in (0, 0.5) for k in (0, 0.5)])
    points = (corners[:, None, :] + base[None, :, :]).reshape(-1, 3)
    sample, owner = voxel_sample(points, 8, 0, size=1.0)
    _check_sample(points, 8, sample, owner)
    assert sorted(sample.tolist()) == [3 * c + 1 for c in range(8)]
    # each point is owned by the middle point of its own cell
    np.testing.assert_array_equal(sample[owner], np.repeat(3 * np.arange(8) + 1, 3))


def test_voxel_sample_grows_grid_and_merges_surplus():
    # 27 cell centres of a 3-grid: at grid 2 only 8 cells, so grid grows to 3 (27 > 9 cells)
    # and 18 surplus cells are merged: exactly 9 distinct real points remain.
    c = (np.arange(3) + 0.5) / 3
    points = np.stack(np.meshgrid(c, c, c, indexing="ij"), -1).reshape(-1, 3)
    for seed in range(5):
        sample, owner = voxel_sample(points, 9, seed, size=1.0)
        _check_sample(points, 9, sample, owner)
        assert np.unique(sample).size == 9


@pytest.mark.parametrize("shape", ["sheet", "line"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_voxel_sample_against_reference_grid(seed, shape):
    gen = np.random.default_rng(seed)
    points = gen.uniform(0, 0.5, (3000, 3))
    points[:, 2] = 0.25 + 0.01 * np.sin(points[:, 0] * 20)  # a wavy sheet
    if shape == "line":  # the grid grows past the trial grids counted in a flat array
        points[:, 1:] = 0.25
    n = 256
    sample, owner = voxel_sample(points, n, seed, size=0.5)
    _check_sample(points, n, sample, owner)
    g, keys = _grid_of(points, n, 0.5)
    # exactly n real, distinct points, in n distinct cells of the final grid
    assert np.unique(sample).size == n
    assert np.unique(keys[sample]).size == n
    # every occupied cell is represented: all its points are owned by one sample
    for key in np.unique(keys):
        assert np.unique(owner[keys == key]).size == 1
    # each group's sample is its member nearest the group mean
    for j in range(n):
        group = np.flatnonzero(owner == j)
        mean = points[group].mean(axis=0)
        dist = np.linalg.norm(points[group] - mean, axis=1)
        assert dist[group == sample[j]][0] == dist.min()


def test_voxel_sample_exactly_n_points_keeps_all():
    points = np.random.default_rng(3).uniform(0, 1, (64, 3))
    sample, owner = voxel_sample(points, 64, 0, size=1.0)
    assert sorted(sample.tolist()) == list(range(64))
    np.testing.assert_array_equal(sample[owner], np.arange(64))


def test_voxel_sample_fewer_than_n_pads_with_repeats():
    points = np.random.default_rng(4).uniform(0, 1, (10, 3))
    sample, owner = voxel_sample(points, 32, 0, size=1.0)
    # every point its own sample (in an order of their own), then repeats
    assert sorted(sample[:10].tolist()) == list(range(10))
    np.testing.assert_array_equal(sample[owner], np.arange(10))
    assert set(sample[10:].tolist()) <= set(range(10))


def test_voxel_sample_identical_points():
    points = np.full((5000, 3), 0.25)
    sample, owner = voxel_sample(points, 2048, 0, size=0.5)
    assert set(sample.tolist()) == {0}
    assert set(owner.tolist()) == {0}


def test_voxel_sample_fewer_distinct_than_n():
    # 300 points at 100 distinct positions, n = 128: each position once, then repeats
    gen = np.random.default_rng(5)
    base = gen.uniform(0, 1, (100, 3))
    points = base[np.arange(300) % 100]
    sample, owner = voxel_sample(points, 128, 0, size=1.0)
    _check_sample(points, 128, sample, owner)
    np.testing.assert_array_equal(np.sort(sample[:100]), np.arange(100))
    # a duplicate is owned by the sample at its position
    np.testing.assert_array_equal(points[sample[owner]], points)


def test_voxel_sample_is_seeded():
    points = np.random.default_rng(6).uniform(0, 1, (4000, 3))
    a = voxel_sample(points, 500, 7)
    b = voxel_sample(points, 500, 7)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def _crack_cube(gen):
    """A dense rock face (z ~ 0.3) crossed by a sparse, deeper crack along x = 0.25."""
    face = gen.uniform(0, 0.5, (40_000, 3))
    face[:, 2] = 0.3 + gen.normal(0, 0.002, 40_000)
    crack = np.column_stack(
        [
            0.25 + gen.uniform(-0.01, 0.01, 300),
            gen.uniform(0, 0.5, 300),
            gen.uniform(0.2, 0.28, 300),
        ]
    )
    return np.concatenate([face, crack]), np.arange(40_300) >= 40_000


def test_sparse_crack_points_survive_voxel_but_not_random_sampling():
    gen = np.random.default_rng(8)
    points, is_crack = _crack_cube(gen)
    n = 2048
    voxel, _ = voxel_sample(points, n, 0, size=0.5)
    rand, _ = random_sample(points, n, 0)
    kept_voxel = int(is_crack[voxel].sum())
    kept_random = int(is_crack[rand].sum())
    # 300 crack points among 40 300: random sampling keeps ~ 300 * 2048 / 40300 ~ 15
    assert kept_random < 35
    assert kept_voxel > 150  # measured: 189 of 300 with this seed
    assert kept_voxel > 8 * kept_random


def test_random_sample_owner_is_nearest_sample():
    points = np.random.default_rng(9).uniform(0, 1, (500, 3))
    sample, owner = random_sample(points, 50, 0)
    _check_sample(points, 50, sample, owner)
    assert np.unique(sample).size == 50
    dist = np.linalg.norm(points[:, None, :] - points[sample][None, :, :], axis=2)
    np.testing.assert_allclose(dist[np.arange(500), owner], dist.min(axis=1))


def test_sampling_rejects_bad_input():
    with pytest.raises(BadInputError, match="shape"):
        voxel_sample(np.zeros((4, 2)), 2)
    with pytest.raises(BadInputError, match="NaN"):
        voxel_sample(np.array([[0.0, np.nan, 0.0]]), 2)
    with pytest.raises(BadInputError, match="n must be"):
        random_sample(np.zeros((4, 3)), 0)


# --- tiling -----------------------------------------------------------------------------------


def _cube_sets(xyz, tiles):
    out = [set() for _ in range(len(xyz))]
    for t in tiles:
        key = tuple(np.round(t.origin, 9))
        for i in t.members:
            out[i].add(key)
    return out


def _reference_cubes(xyz, d, s):
    """Brute force: every cube origin anchor + k*s that holds the point, half-open cubes."""
    anchor = np.floor(xyz.min(axis=0) / s) * s
    reach = int(math.ceil(d / s - 1e-9))
    out = []
    for p in xyz:
        hi = np.floor((p - anchor) / s).astype(int)
        per_axis = []
        for ax in range(3):
            ks = [
                k
                for k in range(hi[ax] - reach, hi[ax] + 1)
                if anchor[ax] + k * s <= p[ax] < anchor[ax] + k * s + d
            ]
            per_axis.append(ks)
        out.append(
            {
                tuple(np.round(anchor + np.array([i, j, k]) * s, 9))
                for i in per_axis[0]
                for j in per_axis[1]
                for k in per_axis[2]
            }
        )
    return out


@pytest.mark.parametrize("stride", [0.5, 0.25, 0.175, 0.3])
def test_tile_membership_matches_brute_force(stride):
    gen = np.random.default_rng(10)
    xyz = gen.uniform([0.1, -0.3, 2.0], [1.7, 0.9, 2.6], (400, 3))
    config = TileConfig(size=0.5, n_points=16, stride=stride, min_points=1)
    tiles = list(iter_tiles(xyz, config, rng=0, stride=stride))
    assert _cube_sets(xyz, tiles) == _reference_cubes(xyz, 0.5, stride)
    for t in tiles:
        inside = (xyz[t.members] >= t.origin) & (xyz[t.members] < t.origin + 0.5)
        assert inside.all()
        assert np.unique(t.members).size == t.members.size


def test_every_point_in_exactly_expected_number_of_tiles():
    gen = np.random.default_rng(11)
    xyz = gen.uniform(0, 2, (5000, 3))
    config = TileConfig(size=0.5, n_points=64, stride=0.5)
    for stride, copies in [(0.5, 1), (0.25, 8)]:
        count = np.zeros(len(xyz), int)
        for t in iter_tiles(xyz, config, rng=0, stride=stride):
            count[t.members] += 1
        assert (count == copies).all()


def test_points_exactly_on_cube_faces():
    # anchor is 0 (a point at the origin); cubes are half-open [origin, origin + d)
    xyz = np.array([[0.0, 0.0, 0.0], [1.0, 0.2, 0.2], [0.5, 0.5, 0.5], [1.5, 1.0, 0.25]])
    config = TileConfig(size=0.5, n_points=4, stride=0.5)
    sets = _cube_sets(xyz, iter_tiles(xyz, config, rng=0))
    assert sets[1] == {(1.0, 0.0, 0.0)}
    assert sets[2] == {(0.5, 0.5, 0.5)}
    assert sets[3] == {(1.5, 1.0, 0.0)}
    sets = _cube_sets(xyz, iter_tiles(xyz, config, rng=0, stride=0.25))
    # x = 1.0 lies in [0.75, 1.25) and [1.0, 1.5), not in [0.5, 1.0)
    assert {o[0] for o in sets[1]} == {0.75, 1.0}
    # z = 0.25 lies in [0.0, 0.5) and [0.25, 0.75), not in [-0.25, 0.25)
    assert {o[2] for o in sets[3]} == {0.0, 0.25}
    assert sets[0] == {(x, y, z) for x in (-0.25, 0.0) for y in (-0.25, 0.0) for z in (-0.25, 0.0)}


def test_tile_sizes_exact_fewer_and_identical():
    n = 32
    config = TileConfig(size=1.0, n_points=n, stride=1.0, min_points=n)
    gen = np.random.default_rng(12)
    exact = gen.uniform(0.0, 1.0, (n, 3))  # cube [0, 1)^3: exactly n points
    few = gen.uniform(0.0, 1.0, (5, 3)) + [2.0, 0.0, 0.0]  # cube [2, 3) x ...: 5 points
    same = np.tile([[4.5, 0.5, 0.5]], (100, 1))  # cube [4, 5) x ...: 100 identical points
    xyz = np.concatenate([exact, few, same])
    tiles = {float(t.origin[0]): t for t in iter_tiles(xyz, config, rng=0)}
    assert sorted(tiles) == [0.0, 2.0, 4.0]
    t = tiles[0.0]
    assert sorted(t.sample.tolist()) == list(range(n)) and t.n_real == n
    t = tiles[2.0]
    assert t.n_real == 5 and t.sample.size == n
    assert sorted(t.sample[:5].tolist()) == t.members.tolist()
    np.testing.assert_array_equal(t.sample[t.owner], t.members)
    assert set(t.sample.tolist()) == set(range(n, n + 5))
    t = tiles[4.0]
    assert t.n_real == 1 and set(t.sample.tolist()) == {t.members[0]}
    assert (t.owner == 0).all()
    # training drops the cube of 5 points, keeps the others
    kept = sorted(float(t.origin[0]) for t in iter_tiles(xyz, config, rng=0, for_training=True))
    assert kept == [0.0, 4.0]


def _sheet(gen, n, normal_axis):
    u, v = gen.uniform(0, 2.0, (2, n))
    w = 0.3 * np.sin(2 * u) + gen.normal(0, 0.003, n)
    cols = [u, v]
    cols.insert(normal_axis, w + 1.0)
    return np.column_stack(cols)


@pytest.mark.parametrize("normal_axis", [0, 1, 2])  # vertical cliffs and a tunnel roof
def test_any_surface_orientation(normal_axis):
    gen = np.random.default_rng(13)
    xyz = _sheet(gen, 20_000, normal_axis)
    config = TileConfig(size=0.5, n_points=128, stride=0.5)
    count = np.zeros(len(xyz), int)
    for t in iter_tiles(xyz, config, rng=1):
        count[t.members] += 1
        assert t.sample.size == 128
        assert np.isin(t.sample, t.members).all()
        if t.members.size >= 128:
            assert t.n_real == 128 and np.unique(t.sample).size == 128
    assert (count == 1).all()


def test_survey_coordinates_keep_tiles_and_detail():
    gen = np.random.default_rng(14)
    xyz = gen.uniform(0, 1.5, (3000, 3))
    shift = np.array([512_000.0, 7_001_000.0, 250.0])  # multiples of the stride
    config = TileConfig(size=0.5, n_points=64, stride=0.25)
    a = list(iter_tiles(xyz, config, rng=3))
    b = list(iter_tiles(xyz + shift, config, rng=3))
    assert len(a) == len(b)
    for ta, tb in zip(a, b, strict=True):
        np.testing.assert_allclose(tb.origin - shift, ta.origin, atol=1e-9)
        np.testing.assert_array_equal(np.sort(ta.members), np.sort(tb.members))
        ca = tile_coordinates(xyz, ta, 0.5)
        cb = tile_coordinates(xyz + shift, tb, 0.5)
        assert ca.dtype == np.float32 and ca.min() >= 0 and ca.max() <= 1
        np.testing.assert_allclose(
            (xyz + shift)[tb.sample] - tb.origin, xyz[tb.sample] - ta.origin, atol=1e-6
        )
        assert cb.min() >= 0 and cb.max() <= 1


def test_tile_coordinates_exact():
    xyz = np.array([[10.0, 20.0, 30.0], [10.25, 20.5, 30.125]])
    config = TileConfig(size=1.0, n_points=2, stride=1.0)
    (tile,) = iter_tiles(xyz, config, rng=0)
    coords = tile_coordinates(xyz, tile, 1.0)
    order = np.argsort(tile.sample)
    np.testing.assert_array_equal(coords[order], [[0, 0, 0], [0.25, 0.5, 0.125]])


def test_iter_tiles_is_seeded_and_lazy():
    xyz = np.random.default_rng(15).uniform(0, 3, (20_000, 3))
    config = TileConfig(size=0.5, n_points=64, stride=0.5)
    a = list(iter_tiles(xyz, config, rng=5))
    b = list(iter_tiles(xyz, config, rng=5))
    assert all(np.array_equal(x.sample, y.sample) for x, y in zip(a, b, strict=True))
    it = iter_tiles(xyz, config, rng=5)
    first = next(it)
    assert first.members.size < len(xyz)


def test_random_sampling_tiles():
    xyz = np.random.default_rng(16).uniform(0, 1, (4000, 3))
    config = TileConfig(size=0.5, n_points=128, stride=0.5, sampling="random")
    count = np.zeros(len(xyz), int)
    for t in iter_tiles(xyz, config, rng=0):
        count[t.members] += 1
        assert np.unique(t.sample).size == 128 == t.n_real
        assert np.isin(t.sample, t.members).all()
    assert (count == 1).all()


def test_iter_tiles_rejects_bad_parameters():
    xyz = np.zeros((10, 3))
    with pytest.raises(ConfigError, match="stride"):
        list(iter_tiles(xyz, TileConfig(size=0.5, stride=0.6)))
    with pytest.raises(ConfigError, match="sampling"):
        list(iter_tiles(xyz, TileConfig(sampling="fps")))
    with pytest.raises(BadInputError, match="NaN"):
        list(iter_tiles(np.full((3, 3), np.nan), TileConfig()))
    with pytest.raises(BadInputError, match="shape"):
        list(iter_tiles(np.zeros((0, 3)), TileConfig()))


# --- features, normalisation, augmentation -----------------------------------------------------


def test_cloud_features_order_and_missing():
    cloud = PointCloud(
        xyz=np.zeros((2, 3)),
        rgb=np.array([[1, 2, 3], [4, 5, 6]]),
        intensity=np.array([0.5, 0.25]),
        meta={"path": "scan.ply"},
    )
    feats = cloud_features(cloud, ["intensity", "rgb"])
    np.testing.assert_array_equal(feats, [[0.5, 1, 2, 3], [0.25, 4, 5, 6]])
    assert feats.dtype == np.float32
    with pytest.raises(BadInputError, match="scan.ply.*intensity"):
        cloud_features(PointCloud(xyz=np.zeros((2, 3)), meta={"path": "scan.ply"}), ["intensity"])
    with pytest.raises(ConfigError, match="normals"):
        cloud_features(cloud, ["normals"])


def test_feature_normalizer_fit_transform_round_trip():
    train = np.array([[0.0, 10.0, 5.0], [255.0, 20.0, 5.0]])
    norm = FeatureNormalizer.fit(train)
    out = norm.transform(np.array([[127.5, 15.0, 5.0], [300.0, 0.0, 7.0]]))
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, [[0.5, 0.5, 0.0], [1.0, 0.0, 1.0]])
    again = FeatureNormalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    np.testing.assert_array_equal(again.transform(train), norm.transform(train))
    with pytest.raises(BadInputError, match="columns"):
        norm.transform(np.zeros((2, 2)))
    with pytest.raises(BadInputError, match="statistics"):
        FeatureNormalizer.from_dict({"low": [0]})


def test_augment_offsets():
    offsets = augment_offsets(0, copies=200, max_shift=0.5)
    assert offsets.shape == (200, 3)
    assert offsets.min() >= 0 and offsets.max() <= 0.5
    assert ((offsets > 0).sum(axis=1) >= 1).all()
    assert 0.3 < (offsets > 0).mean() < 0.7  # random axes, not always all three
    np.testing.assert_array_equal(offsets, augment_offsets(0, copies=200))


def test_jitter_bounded_and_scaled():
    xyz = np.zeros((100_000, 3), np.float32)
    out = jitter(xyz, 0, sigma=0.001, clip=0.005)
    assert out.dtype == np.float32 and out.shape == xyz.shape
    assert np.abs(out).max() <= 0.005 + 1e-9
    assert 0.00095 < out.std() < 0.00105
    clipped = jitter(np.zeros((10_000, 3)), 1, sigma=0.01, clip=0.005)
    assert np.isclose(np.abs(clipped).max(), 0.005)


@pytest.mark.parametrize("seed", range(3))
def test_voxel_samples_do_not_depend_on_the_order_of_the_points(seed) -> None:
    gen = np.random.default_rng(seed)
    points = np.round(gen.uniform(0.0, 1.0, (3000, 3)), 2)  # rounded: equal coordinates too
    perm = gen.permutation(len(points))
    sample, owner = voxel_sample(points, 256, 7, size=1.0)
    sample_p, owner_p = voxel_sample(points[perm], 256, 7, size=1.0)
    np.testing.assert_array_equal(points[perm][sample_p], points[sample])
    np.testing.assert_array_equal(points[perm][sample_p[owner_p]], points[sample[owner]][perm])
    config = TileConfig(size=0.5, n_points=64, stride=0.5, min_points=1)
    tiles = {tuple(t.origin): points[t.sample] for t in iter_tiles(points, config, rng=3)}
    moved = points[perm]
    shuffled = {tuple(t.origin): moved[t.sample] for t in iter_tiles(moved, config, rng=3)}
    assert tiles.keys() == shuffled.keys()
    for key, pts in tiles.items():
        np.testing.assert_array_equal(shuffled[key], pts)
