"""Simulated scans: determinism, truth consistency, occlusion, distractors, dataset assembly."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pointcrack3d.cloud import PointCloud
from pointcrack3d.dataset import crack_centred, split_by_crack
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.synth import make_scene
from pointcrack3d.synth.scanner import march_rays
from pointcrack3d.synth.surface import value_noise


@pytest.fixture(scope="module")
def tiny_scenes():
    return [make_scene("tiny", seed) for seed in range(5)]


def _f1(truth: np.ndarray, pred: np.ndarray) -> float:
    tp = float((truth & pred).sum())
    return 0.0 if tp == 0 else 2 * tp / (truth.sum() + pred.sum())


def test_same_seed_same_scene_other_seed_other_scene(tiny_scenes):
    again = make_scene("tiny", 1)
    first = tiny_scenes[1]
    for name in ("xyz", "rgb", "intensity", "labels", "instance"):
        np.testing.assert_array_equal(getattr(again.cloud, name), getattr(first.cloud, name))
    assert again.crack_table() == first.crack_table()
    assert len(tiny_scenes[2].cloud) != len(first.cloud) or not np.array_equal(
        tiny_scenes[2].cloud.xyz, first.cloud.xyz
    )


def test_tiny_preset_is_small_and_has_every_attribute(tiny_scenes):
    for scene in tiny_scenes:
        c = scene.cloud
        assert 5_000 < len(c) <= 50_000
        c.validate()
        assert c.xyz.dtype == np.float64 and c.rgb.dtype == np.uint8
        assert 0.0 <= c.intensity.min() and c.intensity.max() <= 1.0
        assert 1 <= len(scene.cracks) <= 3


def test_labels_instances_and_truth_agree(tiny_scenes):
    for scene in tiny_scenes:
        c = scene.cloud
        np.testing.assert_array_equal(c.labels, (c.instance > 0).astype(np.int32))
        ids = np.unique(c.instance[c.instance > 0])
        np.testing.assert_array_equal(ids, np.arange(1, len(scene.cracks) + 1))
        counts = np.bincount(c.instance, minlength=len(scene.cracks) + 1)
        rows = scene.crack_table()
        for crack, row in zip(scene.cracks, rows, strict=True):
            assert crack.n_points == counts[crack.id] == row["n_points"] > 0
            assert row["id"] == crack.id
            assert {"length_m", "width_max_m", "width_mean_m", "centroid_x"} <= set(row)
            np.testing.assert_allclose(
                [row["centroid_x"], row["centroid_y"], row["centroid_z"]],
                c.xyz[c.instance == crack.id].mean(axis=0),
            )


def test_crack_points_lie_in_their_groove(tiny_scenes):
    for scene in tiny_scenes:
        c = scene.cloud
        for crack in scene.cracks:
            line = np.vstack([crack.trace, *crack.branches])
            seg = np.linalg.norm(np.diff(crack.trace, axis=0), axis=1).sum()
            dist, _ = cKDTree(line).query(c.xyz[c.instance == crack.id])
            assert dist.max() <= crack.width_max_m / 2 + crack.depth_max_m + 0.02
            assert crack.length_m >= seg - 1e-9


def test_widths_in_range_and_tapering():
    scenes = [
        make_scene("tiny", s, width_range=(0.005, 0.35), length_range=(0.5, 1.2)) for s in (0, 1)
    ]
    for crack in [c for s in scenes for c in s.cracks]:
        assert 0.005 <= crack.width_max_m <= 0.35
        assert 0 < crack.width_mean_m < crack.width_max_m
        assert crack.widths.max() == pytest.approx(crack.width_max_m)
        assert crack.widths[0] < 0.2 * crack.width_max_m  # tapering ends
        assert crack.widths[-1] < 0.2 * crack.width_max_m
        assert crack.trace.shape == (crack.widths.size, 3)
        assert crack.depth_max_m >= 2.9 * crack.width_max_m or crack.depth_max_m == 1.0


def test_crack_interiors_are_sparser_than_surface(tiny_scenes):
    inside, outside = [], []
    for scene in tiny_scenes[:4]:
        c = scene.cloud
        dist, _ = cKDTree(c.xyz).query(c.xyz, k=5)
        spacing = dist[:, 1:].mean(axis=1)
        inside.append(spacing[c.labels == 1])
        outside.append(spacing[c.labels == 0])
    ratio = np.median(np.concatenate(inside)) / np.median(np.concatenate(outside))
    assert ratio > 1.3


def test_darkest_points_are_not_the_cracks(tiny_scenes):
    scores = []
    for scene in tiny_scenes:
        c = scene.cloud
        brightness = c.rgb.astype(float).mean(axis=1)
        truth = c.labels == 1
        share = truth.mean()
        best = max(
            _f1(truth, brightness <= np.quantile(brightness, k))
            for k in (share / 2, share, 2 * share, 0.05, 0.1, 0.2)
        )
        scores.append(best)
    assert np.mean(scores) < 0.3


def test_survey_offset_shifts_everything_exactly():
    offset = (512000.0, 7010000.0, 100.0)
    a = make_scene("tiny", 3, n_cracks=1)
    b = make_scene("tiny", 3, n_cracks=1, survey_offset=offset)
    np.testing.assert_allclose(b.cloud.xyz - offset, a.cloud.xyz, atol=1e-8)
    np.testing.assert_allclose(b.cracks[0].trace - offset, a.cracks[0].trace, atol=1e-8)
    np.testing.assert_array_equal(a.cloud.labels, b.cloud.labels)


def test_orientation_turns_the_cliff():
    east = make_scene("tiny", 2, orientation=(0.0, 0.0), n_cracks=0)
    north = make_scene("tiny", 2, orientation=(90.0, 0.0), n_cracks=0)
    ext_e = np.ptp(east.cloud.xyz, axis=0)
    ext_n = np.ptp(north.cloud.xyz, axis=0)
    assert ext_e[0] > 1.1 and ext_e[1] < 0.6  # a vertical wall along x
    assert ext_n[1] > 1.1 and ext_n[0] < 0.6
    assert len(east.cracks) == 0 and east.cloud.labels.sum() == 0


def test_tunnel_surrounds_the_scanner_and_scans_merge():
    one = make_scene("tiny", 4, kind="tunnel")
    two = make_scene("tiny", 4, kind="tunnel", n_scans=2)
    pos = np.asarray(one.meta["scanner_positions"][0])
    rel = one.cloud.xyz - pos
    az = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
    assert np.histogram(az, bins=12, range=(-180, 180))[0].min() > 0
    assert (rel[:, 2] > 0.5).mean() > 0.3  # roof above the scanner
    assert len(two.cloud) > 1.5 * len(one.cloud)
    assert len(two.meta["scanner_positions"]) == 2
    np.testing.assert_array_equal(two.cloud.labels, (two.cloud.instance > 0).astype(np.int32))


def test_bad_overrides_are_config_errors():
    with pytest.raises(ConfigError, match="colour"):
        make_scene("tiny", 0, colour="red")
    with pytest.raises(ConfigError, match="huge"):
        make_scene("huge")
    with pytest.raises(ConfigError, match="cave"):
        make_scene("tiny", kind="cave")
    with pytest.raises(ConfigError, match="width_range"):
        make_scene("tiny", width_range=(0.1, 0.01))


def test_split_by_crack_exact_and_disjoint():
    instance = np.repeat(np.arange(10), 3)  # ids 1..9 plus surface 0
    train, val, test = split_by_crack(instance, seed=7)
    assert (train.size, val.size, test.size) == (4, 2, 3)
    np.testing.assert_array_equal(np.sort(np.concatenate([train, val, test])), np.arange(1, 10))
    again = split_by_crack(instance, seed=7)
    for a, b in zip((train, val, test), again, strict=True):
        np.testing.assert_array_equal(a, b)
    tr, va, te = split_by_crack(np.array([0, 5, 9, 12]), fractions=(1 / 3, 1 / 3, 1 / 3))
    assert tr.size == va.size == te.size == 1
    with pytest.raises(BadInputError, match="fractions"):
        split_by_crack(instance, fractions=(0.5, 0.5, 0.5))


def test_crack_centred_hand_made():
    x = np.array([0.0, 0.0, 0.05, 0.10, 0.15, 0.2, -0.15001])
    xyz = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    instance = np.array([1, 1, 2, 0, 0, 0, 0])
    cloud = PointCloud(xyz=xyz, labels=(instance > 0).astype(np.int32), instance=instance)
    np.testing.assert_array_equal(crack_centred(cloud, [1], distance=0.15), [0, 1, 3, 4])
    np.testing.assert_array_equal(crack_centred(cloud, None, distance=0.15), [0, 1, 2, 3, 4, 5])
    assert crack_centred(cloud, [3]).size == 0
    with pytest.raises(BadInputError, match="instance"):
        crack_centred(PointCloud(xyz=xyz))


def test_crack_centred_matches_brute_force(tiny_scenes):
    c = tiny_scenes[0].cloud
    ids = np.array([1, 3])
    got = crack_centred(c, ids, distance=0.05)
    chosen = np.isin(c.instance, ids)
    tree = cKDTree(c.xyz[chosen])
    d, _ = tree.query(c.xyz)
    expect = np.flatnonzero(chosen | ((c.labels == 0) & (d <= 0.05 + 1e-9)))
    np.testing.assert_array_equal(got, expect)


def test_value_noise_is_smooth_unit_variance():
    rng = np.random.default_rng(0)
    field = value_noise(rng, (400, 300), 0.005, 0.1)
    assert abs(field.std() - 1) < 0.25 and abs(field.mean()) < 0.3
    assert np.abs(np.diff(field, axis=0)).max() < 0.5  # smooth at 5 mm for a 10 cm feature


def test_march_rays_against_plane_and_brute_force():
    cell = 0.01
    u = np.arange(101) * cell
    h = (0.05 * np.sin(u[:, None] * 20) * np.cos(u[None, :] * 15)).astype(np.float32)
    origin = np.array([0.5, 0.5, 2.0])
    rng = np.random.default_rng(1)
    target = np.column_stack([rng.uniform(0.2, 0.8, 50), rng.uniform(0.2, 0.8, 50), np.zeros(50)])
    dirs = target - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t0 = np.zeros(50)
    t1 = np.full(50, 3.0)
    got = march_rays(h, cell, origin, dirs, t0, t1, 0.005)
    # brute force: fine steps along each ray, first sample below the surface
    from scipy.interpolate import RegularGridInterpolator

    surf = RegularGridInterpolator((u, u), h.astype(np.float64))
    ts = np.linspace(1.5, 2.5, 20001)
    for k in range(50):
        p = origin + ts[:, None] * dirs[k]
        below = np.flatnonzero(p[:, 2] <= surf(p[:, :2]))
        assert got[k] == pytest.approx(ts[below[0]], abs=1e-4)
    flat = np.zeros((11, 11), dtype=np.float32) + 0.25
    down = np.array([[0.0, 0.0, -1.0]])
    t = march_rays(flat, 0.1, np.array([0.5, 0.5, 1.0]), down, np.zeros(1), np.full(1, 2.0), 0.05)
    assert t[0] == pytest.approx(0.75, abs=1e-6)
