"""Write-then-read gives back every point, in order, with every attribute."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud
from pointcrack3d.io import read_cloud, write_cloud

# format suffix -> coordinate tolerance (the format's own precision)
FORMATS = {"ply": 0.0, "npz": 0.0, "pcd": 0.0, "xyz": 0.0, "csv": 0.0, "txt": 0.0,
           "las": 5e-7, "laz": 5e-7}  # fmt: skip


def _cloud(rng: np.random.Generator, n: int = 300) -> PointCloud:
    return PointCloud(
        xyz=rng.uniform(-5, 5, (n, 3)),
        rgb=rng.integers(0, 256, (n, 3), dtype=np.uint8),
        intensity=rng.uniform(0, 1, n).astype(np.float32),
        labels=rng.integers(0, 2, n).astype(np.int32),
        instance=rng.integers(0, 6, n).astype(np.int32),
        fields={
            "crack_prob": rng.uniform(0, 1, n).astype(np.float32),
            "crack_id": rng.integers(0, 9, n).astype(np.int32),
            "scalar_Curvature": rng.normal(size=n),
            "return_count": rng.integers(0, 60000, n).astype(np.uint16),
        },
    )


@pytest.mark.parametrize("suffix", sorted(FORMATS))
def test_round_trip_every_attribute(tmp_path, rng, suffix):
    cloud = _cloud(rng)
    path = write_cloud(cloud, tmp_path / f"c.{suffix}")
    back = read_cloud(path)
    assert len(back) == len(cloud)
    assert np.abs(back.xyz - cloud.xyz).max() <= FORMATS[suffix]
    for name in ("rgb", "intensity", "labels", "instance"):
        assert np.array_equal(getattr(back, name), getattr(cloud, name)), name
        assert getattr(back, name).dtype == getattr(cloud, name).dtype
    assert set(back.fields) == set(cloud.fields)
    for name, value in cloud.fields.items():
        assert np.array_equal(back.fields[name], value), name
        if suffix not in ("xyz", "csv", "txt"):  # text keeps values, reads float64
            assert back.fields[name].dtype == value.dtype
    assert back.meta["dropped_nonfinite"] == 0
    assert back.meta["path"] == str(path)


@pytest.mark.parametrize("suffix", sorted(FORMATS))
def test_absent_attributes_stay_absent(tmp_path, rng, suffix):
    cloud = PointCloud(xyz=rng.uniform(0, 1, (20, 3)))
    back = read_cloud(write_cloud(cloud, tmp_path / f"c.{suffix}"))
    assert back.rgb is None and back.intensity is None
    assert back.labels is None and back.instance is None
    assert back.fields == {}


@pytest.mark.parametrize("suffix", ["ply", "las", "pcd", "xyz", "npz"])
def test_survey_coordinates_keep_submillimetre(tmp_path, rng, suffix):
    n = 2000
    xyz = np.column_stack([5e5 + rng.uniform(0, 50, n), 7e6 + rng.uniform(0, 50, n),
                           rng.uniform(100, 110, n)])  # fmt: skip
    back = read_cloud(write_cloud(PointCloud(xyz=xyz), tmp_path / f"s.{suffix}"))
    assert np.abs(back.xyz - xyz).max() < 1e-4
    origin = back.xyz.min(axis=0)
    local = back.local_xyz(origin)
    assert local.dtype == np.float32
    rebuilt = local.astype(np.float64) + origin
    assert np.abs(rebuilt - xyz).max() < 1e-4  # float32 work keeps 0.1 mm
    again = read_cloud(write_cloud(PointCloud(xyz=rebuilt), tmp_path / f"t.{suffix}"))
    assert np.abs(again.xyz - xyz).max() < 1e-4


def test_las_uses_fine_scale_and_reuses_it(tmp_path, rng):
    xyz = np.array([[5e5, 7e6, 10.0], [5e5 + 1.2345678, 7e6 + 2.5, 10.000001]])
    back = read_cloud(write_cloud(PointCloud(xyz=xyz), tmp_path / "a.las"))
    assert back.meta["las_scales"] == [1e-6, 1e-6, 1e-6]
    assert np.abs(back.xyz - xyz).max() <= 5e-7
    again = read_cloud(write_cloud(back, tmp_path / "b.las"))
    assert np.array_equal(again.xyz, back.xyz)  # same scale and offset: bit-exact


def test_las_16_bit_colour_and_float_labels_stored_losslessly(tmp_path, rng):
    n = 50
    cloud = PointCloud(
        xyz=rng.uniform(0, 1, (n, 3)),
        rgb=np.zeros((n, 3), np.uint8),
        intensity=np.arange(n, dtype=np.float32) * 1000,  # whole numbers: LAS intensity
        labels=np.arange(n, dtype=np.int32) * 10,  # beyond 255: extra bytes
    )
    back = read_cloud(write_cloud(cloud, tmp_path / "a.las"))
    assert np.array_equal(back.labels, cloud.labels)
    assert np.array_equal(back.intensity, cloud.intensity)
    assert np.array_equal(back.rgb, cloud.rgb)


def test_write_is_atomic_and_refuses_overwrite(tmp_path, rng, monkeypatch):
    from pointcrack3d.errors import OutputExistsError
    from pointcrack3d.io import ply

    cloud = _cloud(rng, 10)
    target = tmp_path / "out.ply"
    write_cloud(cloud, target)
    first = target.read_bytes()
    with pytest.raises(OutputExistsError):
        write_cloud(cloud, target)

    def broken(c, p):
        p.write_bytes(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(ply, "write_ply", broken)
    with pytest.raises(KeyboardInterrupt):
        write_cloud(cloud, target, overwrite=True)
    assert target.read_bytes() == first
    with pytest.raises(KeyboardInterrupt):
        write_cloud(cloud, tmp_path / "new.ply")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.ply"]
    monkeypatch.undo()
    write_cloud(_cloud(rng, 12), target, overwrite=True)
    assert len(read_cloud(target)) == 12


def test_format_given_explicitly_not_from_temp_name(tmp_path, rng):
    cloud = _cloud(rng, 10)
    path = write_cloud(cloud, tmp_path / "c.bin", format="ply")
    assert path.read_bytes().startswith(b"ply\n")


def test_outputs_get_the_permissions_of_an_ordinary_new_file(tmp_path, tiny_cloud):
    import os
    import stat

    from pointcrack3d.config import ModelConfig, TileConfig
    from pointcrack3d.io import write_cloud
    from pointcrack3d.model import PointConvSegNet
    from pointcrack3d.model.file import ModelBundle, save_model

    net = PointConvSegNet(0, ModelConfig(width=0.125, n_centroids=(16, 8, 4, 2)))
    bundle = ModelBundle(net, (), None, TileConfig(n_points=16), {})
    umask = os.umask(0o022)
    try:
        paths = [write_cloud(tiny_cloud, tmp_path / "a.ply")]
        paths.append(save_model(bundle, tmp_path / "m.safetensors"))  # written by safetensors
    finally:
        os.umask(umask)
    for path in paths:
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, path


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_float_intensity_fills_the_standard_field_and_reads_back_exactly(tmp_path, suffix):
    import laspy

    rng = np.random.default_rng(2)
    intensity = rng.random(200).astype(np.float32) * 0.8 + 0.1
    cloud = PointCloud(xyz=rng.random((200, 3)), intensity=intensity)
    path = write_cloud(cloud, tmp_path / f"a{suffix}")
    las = laspy.read(path)
    # Other LAS tools see the intensity, its range stretched over 0..65535.
    assert las.intensity.min() == 0 and las.intensity.max() == 65535
    order = np.argsort(intensity)
    assert (np.diff(las.intensity[order].astype(np.int64)) >= 0).all()
    np.testing.assert_array_equal(read_cloud(path).intensity, intensity)
