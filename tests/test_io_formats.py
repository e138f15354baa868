"""Format details: PLY flavours, CloudCompare names, LAS 1.2, E57 scans, PCD, text columns."""

from __future__ import annotations

import laspy
import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from pointcrack3d.errors import BadInputError
from pointcrack3d.io import read_cloud


def _vertices(n: int, rng: np.random.Generator, coord: str = "f4") -> np.ndarray:
    v = np.empty(n, dtype=[("x", coord), ("y", coord), ("z", coord), ("red", "u1"),
                           ("green", "u1"), ("blue", "u1"), ("scalar_Scalar_field", "f4"),
                           ("scalar_Classification", "f4"), ("scalar_Extra", "i2")])  # fmt: skip
    for k in "xyz":
        v[k] = rng.uniform(-1, 1, n)
    for k in ("red", "green", "blue"):
        v[k] = rng.integers(0, 256, n)
    v["scalar_Scalar_field"] = rng.uniform(0, 100, n)
    v["scalar_Classification"] = rng.integers(0, 2, n)
    v["scalar_Extra"] = rng.integers(-300, 300, n)
    return v


@pytest.mark.parametrize("text, byte_order", [(False, "<"), (False, ">"), (True, "=")])
@pytest.mark.parametrize("coord", ["f4", "f8"])
def test_ply_flavours_with_cloudcompare_names(tmp_path, rng, text, byte_order, coord):
    v = _vertices(40, rng, coord)
    face = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "O")])
    path = tmp_path / "cc.ply"
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(face, "face")],
            text=text, byte_order=byte_order).write(str(path))  # fmt: skip
    cloud = read_cloud(path)
    assert np.array_equal(cloud.xyz, np.column_stack([v["x"], v["y"], v["z"]]).astype(float))
    assert np.array_equal(cloud.rgb, np.column_stack([v["red"], v["green"], v["blue"]]))
    assert np.array_equal(cloud.intensity, v["scalar_Scalar_field"])
    assert np.array_equal(cloud.labels, v["scalar_Classification"].astype(np.int32))
    assert list(cloud.fields) == ["scalar_Extra"]
    assert np.array_equal(cloud.fields["scalar_Extra"], v["scalar_Extra"])
    assert cloud.meta["source_names"] == {
        "intensity": "scalar_Scalar_field", "labels": "scalar_Classification"
    }  # fmt: skip


def test_field_mapping_choices(tmp_path, rng):
    v = _vertices(10, rng)
    path = tmp_path / "cc.ply"
    PlyData([PlyElement.describe(v, "vertex")]).write(str(path))
    cloud = read_cloud(path, intensity_field="none", label_field="SCALAR_EXTRA")
    assert cloud.intensity is None
    assert np.array_equal(cloud.labels, v["scalar_Extra"])
    assert set(cloud.fields) == {"scalar_Scalar_field", "scalar_Classification"}
    with pytest.raises(BadInputError, match="intensity field 'refl' not found"):
        read_cloud(path, intensity_field="refl")


def test_labels_file_overrides(tmp_path, rng):
    v = _vertices(10, rng)
    path = tmp_path / "cc.ply"
    PlyData([PlyElement.describe(v, "vertex")]).write(str(path))
    mask = np.zeros(10, bool)
    mask[[2, 5]] = True
    np.save(tmp_path / "mask.npy", mask)
    cloud = read_cloud(path, labels_file=tmp_path / "mask.npy")
    assert cloud.labels.tolist() == [0, 0, 1, 0, 0, 1, 0, 0, 0, 0]
    assert np.array_equal(cloud.fields["scalar_Classification"], v["scalar_Classification"])
    np.save(tmp_path / "short.npy", mask[:9])
    with pytest.raises(BadInputError, match=r"short.npy.*\(10,\)"):
        read_cloud(path, labels_file=tmp_path / "short.npy")


def test_16_bit_and_float_colours_are_scaled(tmp_path):
    v = np.array([(0, 0, 0, 65535, 257, 0), (1, 0, 0, 0, 0, 0)],
                 dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u2"), ("green", "u2"),
                        ("blue", "u2")])  # fmt: skip
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "a.ply"))
    assert read_cloud(tmp_path / "a.ply").rgb.tolist() == [[255, 1, 0], [0, 0, 0]]
    (tmp_path / "b.csv").write_text("x,y,z,r,g,b\n0,0,0,1.0,0.5,0\n1,1,1,0,0,0\n")
    assert read_cloud(tmp_path / "b.csv").rgb.tolist() == [[255, 128, 0], [0, 0, 0]]


@pytest.mark.parametrize("version, point_format", [("1.2", 3), ("1.3", 1), ("1.4", 8)])
def test_las_versions_written_by_laspy(tmp_path, rng, version, point_format):
    n = 30
    las = laspy.create(point_format=point_format, file_version=version)
    las.header.scales, las.header.offsets = [0.001] * 3, [5e5, 7e6, 0]
    las.x, las.y, las.z = (
        5e5 + rng.uniform(0, 9, n),
        7e6 + rng.uniform(0, 9, n),
        rng.uniform(size=n),
    )
    las.intensity = rng.integers(0, 4000, n)
    las.classification = rng.integers(0, 2, n)
    las.gps_time = rng.uniform(0, 1e5, n)
    if "red" in las.point_format.dimension_names:
        las.red = rng.integers(0, 65536, n)
        las.green = las.blue = np.full(n, 65535)
    path = tmp_path / "a.las"
    las.write(str(path))
    cloud = read_cloud(path)
    assert np.allclose(cloud.xyz, np.column_stack([las.x, las.y, las.z]), atol=1e-9, rtol=0)
    assert np.array_equal(cloud.intensity, np.asarray(las.intensity, np.float32))
    assert np.array_equal(cloud.labels, np.asarray(las.classification))
    assert np.array_equal(cloud.fields["gps_time"], las.gps_time)
    assert "user_data" not in cloud.fields  # all-zero standard dimensions are not kept
    if "red" in las.point_format.dimension_names:
        assert np.array_equal(cloud.rgb[:, 0], np.round(np.asarray(las.red) / 257))
        assert (cloud.rgb[:, 1:] == 255).all()


def test_e57_scans_with_poses_and_invalid_points(tmp_path, rng):
    import pye57

    path = tmp_path / "two.e57"
    e57 = pye57.E57(str(path), mode="w")
    n = 8
    scans = []
    for k in range(2):
        xyz = rng.uniform(0, 1, (n, 3))
        data = {
            "cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2],
            "intensity": rng.uniform(0, 1, n),
            "colorRed": rng.integers(0, 256, n).astype(np.uint8),
            "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
            "colorBlue": rng.integers(0, 256, n).astype(np.uint8),
            "cartesianInvalidState": (np.arange(n) == k).astype(np.int8),
        }  # fmt: skip
        half = np.sqrt(0.5)  # 90 degrees about z: (x, y) -> (-y, x)
        e57.write_scan_raw(data, rotation=np.array([half, 0, 0, half]),
                           translation=np.array([100.0 * k, 0, 1]))  # fmt: skip
        scans.append(data)
    e57.close()
    cloud = read_cloud(path)
    assert len(cloud) == 2 * (n - 1)
    assert cloud.meta["dropped_invalid"] == 2
    for k, data in enumerate(scans):
        keep = data["cartesianInvalidState"] == 0
        sel = cloud.fields["scan_index"] == k
        x, y, z = (data[f"cartesian{c}"][keep].astype(np.float32) for c in "XYZ")
        expected = np.column_stack([-y + 100.0 * k, x, z + 1.0])
        assert np.allclose(cloud.xyz[sel], expected, atol=1e-5)
        assert np.array_equal(cloud.rgb[sel, 0], data["colorRed"][keep])
        assert np.allclose(cloud.intensity[sel], data["intensity"][keep], atol=1e-6)


def test_pcd_ascii_with_packed_rgb_and_count(tmp_path):
    packed = np.array([(10 << 16) | (20 << 8) | 30], dtype=np.uint32).view(np.float32)[0]
    (tmp_path / "a.pcd").write_text(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb normal label\nSIZE 4 4 4 4 4 4\n"
        "TYPE F F F F F U\nCOUNT 1 1 1 1 3 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS 2\nDATA ascii\n1 2 3 {float(packed)!r} 0 0 1 1\n4 5 6 0 1 0 0 0\n"
    )
    cloud = read_cloud(tmp_path / "a.pcd")
    assert cloud.xyz.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert cloud.rgb.tolist() == [[10, 20, 30], [0, 0, 0]]
    assert cloud.labels.tolist() == [1, 0]
    assert cloud.fields["normal"].tolist() == [[0, 0, 1], [1, 0, 0]]


def test_text_header_columns_and_defaults(tmp_path):
    (tmp_path / "cc.txt").write_text("//X Y Z R G B Scalar_field\n1 2 3 10 20 30 0.5\n")
    cloud = read_cloud(tmp_path / "cc.txt")
    assert cloud.rgb.tolist() == [[10, 20, 30]]
    assert cloud.intensity.tolist() == [0.5]  # CloudCompare's default scalar field name
    assert cloud.fields == {}
    (tmp_path / "plain.xyz").write_text("1 2 3 7\n4 5 6 8\n")
    assert read_cloud(tmp_path / "plain.xyz").intensity.tolist() == [7, 8]
    cloud = read_cloud(tmp_path / "plain.xyz", columns=["z", "y", "x", "label"])
    assert cloud.xyz.tolist() == [[3, 2, 1], [6, 5, 4]]
    assert cloud.labels.tolist() == [7, 8]
    (tmp_path / "semi.csv").write_text("x;y;z;crack\r\n1;2;3;1\r\n\r\n4;5;6;0\r\n")
    assert read_cloud(tmp_path / "semi.csv").fields["crack"].tolist() == [1, 0]
