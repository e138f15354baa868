"""The simulator's wider world: concrete and masonry, veins and paint, scanner intensity units."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pointcrack3d.errors import ConfigError
from pointcrack3d.synth import make_scene
from pointcrack3d.synth.surface import mortar_joints, paint_traces


@pytest.fixture(scope="module")
def concrete():
    return make_scene("tiny", 4, material="concrete", n_cracks=3)


def test_concrete_cracks_are_wide_shallow_damaged_zones_labelled_whole(concrete):
    c = concrete.cloud
    assert len(concrete.cracks) >= 1
    np.testing.assert_array_equal(c.labels, (c.instance > 0).astype(np.int32))
    for crack in concrete.cracks:
        assert 0.01 <= crack.width_max_m <= 0.2  # the built materials' default widths
        assert crack.depth_max_m <= 0.2 * crack.width_max_m + 1e-9  # shallow zone
        pts = c.xyz[c.instance == crack.id]
        dist, _ = cKDTree(np.vstack([crack.trace, *crack.branches])).query(pts)
        assert dist.max() <= crack.width_max_m / 2 + 0.02
        # points across the zone, not only down its narrow core
        assert np.quantile(dist, 0.9) > 0.15 * crack.width_max_m


def test_concrete_is_flatter_than_rock(concrete):
    rock = make_scene("tiny", 4, n_cracks=3)

    def roughness(cloud):
        sel = cloud.labels == 0
        xyz = cloud.xyz[sel]
        _, idx = cKDTree(xyz).query(xyz[::50], k=32)
        nbr = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)
        return np.median(np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nbr, nbr))[:, 0])

    assert roughness(concrete.cloud) < 0.5 * roughness(rock.cloud)


def test_masonry_joints_are_not_cracks():
    scene = make_scene("tiny", 2, material="masonry", n_cracks=0)
    assert scene.cloud.labels.sum() == 0 and scene.cracks == []
    depth = mortar_joints(np.random.default_rng(0), (400, 300), 0.0025)
    assert depth.min() == 0.0 and 0.004 <= depth.max() <= 0.015
    share = (depth > 0).mean()
    assert 0.03 < share < 0.35  # joints a few mm wide between blocks 7-45 cm


def test_paint_strokes_change_only_the_colour_they_are_given():
    alb = np.full((3, 200, 200), 0.5, dtype=np.float32)
    colours = np.array([[0.1, 0.2, 0.3]])
    paint_traces(np.random.default_rng(1), alb, 0.005, 3, (0.01, 0.02), (0.3, 0.6), colours)
    changed = np.any(alb != 0.5, axis=0)
    assert 0 < changed.mean() < 0.2
    # every changed node lies between the base and the stroke's colour, channel by channel
    for ch in range(3):
        v = alb[ch][changed]
        lo, hi = sorted((0.5, colours[0, ch]))
        assert (v >= lo - 1e-6).all() and (v <= hi + 1e-6).all()


def test_veins_add_colour_lines_without_labels():
    plain = make_scene("tiny", 6, n_cracks=0)
    veined = make_scene("tiny", 6, n_cracks=0, n_veins=20)
    assert plain.cloud.labels.sum() == veined.cloud.labels.sum() == 0
    assert not np.array_equal(plain.cloud.rgb, veined.cloud.rgb)


@pytest.mark.parametrize("units", ["counts", "las", "db"])
def test_intensity_units_keep_points_and_order(units):
    unit = make_scene("tiny", 3, material="concrete")
    other = make_scene("tiny", 3, material="concrete", intensity_units=units)
    for name in ("xyz", "rgb", "labels", "instance"):
        np.testing.assert_array_equal(getattr(unit.cloud, name), getattr(other.cloud, name))
    a, b = unit.cloud.intensity.astype(np.float64), other.cloud.intensity.astype(np.float64)
    order = np.argsort(a, kind="stable")
    assert (np.diff(b[order]) >= -1e-4).all()  # a monotone map of the 0..1 intensity
    if units == "db":
        assert b.max() < 6 and b.min() < 0
    else:
        np.testing.assert_array_equal(b, np.rint(b))
        assert b.max() > 100 and (units != "las" or b.max() <= 65535)
    assert other.meta["intensity_units"] == units


def test_random_units_are_drawn_from_the_seed():
    scenes = [make_scene("tiny", s, intensity_units="random") for s in range(8)]
    drawn = {s.meta.get("intensity_units", "unit") for s in scenes}
    assert len(drawn) >= 2 and drawn <= {"unit", "counts", "las", "db"}


def test_range_noise_spreads_points_off_the_surface():
    calm = make_scene("tiny", 5, material="concrete", n_cracks=0, range_noise=0.0)
    noisy = make_scene("tiny", 5, material="concrete", n_cracks=0, range_noise=0.004)

    def spread(cloud):
        xyz = cloud.xyz
        _, idx = cKDTree(xyz).query(xyz[::40], k=16)
        nbr = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)
        return np.median(np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nbr, nbr))[:, 0])

    assert spread(noisy.cloud) > 4 * spread(calm.cloud)


def test_bad_material_units_and_noise_are_config_errors():
    with pytest.raises(ConfigError, match="wood"):
        make_scene("tiny", material="wood")
    with pytest.raises(ConfigError, match="furlongs"):
        make_scene("tiny", intensity_units="furlongs")
    with pytest.raises(ConfigError, match="range_noise"):
        make_scene("tiny", range_noise=-0.001)
    with pytest.raises(ConfigError, match="n_veins"):
        make_scene("tiny", n_veins=-1)
