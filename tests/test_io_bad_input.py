"""Bad input: a typed error naming the file and the problem, never a traceback or a hang."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.io import read_cloud, write_cloud


def _written(tmp_path, rng, suffix, n=100):
    cloud = PointCloud(xyz=rng.uniform(0, 1, (n, 3)), labels=np.zeros(n, np.int32),
                       rgb=rng.integers(0, 256, (n, 3), dtype=np.uint8))  # fmt: skip
    return write_cloud(cloud, tmp_path / f"good.{suffix}")


@pytest.mark.parametrize("suffix", ["ply", "pcd", "las", "laz", "npz"])
def test_truncated_binary_body(tmp_path, rng, suffix):
    path = _written(tmp_path, rng, suffix, n=5000)
    data = path.read_bytes()
    bad = tmp_path / f"cut.{suffix}"
    bad.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(BadInputError) as err:
        read_cloud(bad)
    assert err.value.path == str(bad)


def test_header_count_beyond_file_is_refused_before_allocating(tmp_path):
    for count in (10**9, 10**15):
        path = tmp_path / f"huge{count}.ply"
        path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex %d\n"
                         b"property double x\nproperty double y\nproperty double z\n"
                         b"end_header\n" % count + b"\0" * 48)  # fmt: skip
        with pytest.raises(BadInputError, match="vertex"):
            read_cloud(path)
    pcd = tmp_path / "huge.pcd"
    pcd.write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000000\n"
                   "HEIGHT 1\nPOINTS 1000000000\nDATA binary\n" + "\0" * 24)  # fmt: skip
    with pytest.raises(BadInputError, match="POINTS = 1000000000"):
        read_cloud(pcd)


def test_las_header_count_beyond_file(tmp_path, rng):
    path = _written(tmp_path, rng, "las", n=10)
    data = bytearray(path.read_bytes())
    data[247:255] = (10**12).to_bytes(8, "little")  # LAS 1.4 64-bit point count
    data[107:111] = (0).to_bytes(4, "little")
    bad = tmp_path / "huge.las"
    bad.write_bytes(bytes(data))
    with pytest.raises(BadInputError, match="huge.las"):
        read_cloud(bad)


def test_ascii_row_with_missing_column_names_the_line(tmp_path):
    (tmp_path / "a.csv").write_text("x,y,z\n1,2,3\n4,5\n7,8,9\n")
    with pytest.raises(BadInputError, match=r"a.csv: line 3: expected 3 values, found 2"):
        read_cloud(tmp_path / "a.csv")
    (tmp_path / "b.csv").write_text("x,y,z\n1,2,3\n4,,6\n")
    with pytest.raises(BadInputError, match="line 3"):
        read_cloud(tmp_path / "b.csv")
    (tmp_path / "c.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0.5 0.5 0.5\n1 1\n2.5 2.5 2.5\n"
    )
    with pytest.raises(BadInputError, match=r"c.ply: line 9: expected 3 values, found 2"):
        read_cloud(tmp_path / "c.ply")
    (tmp_path / "d.xyz").write_text("1 2 3\n4 five 6\n")
    with pytest.raises(BadInputError, match=r"line 2: 'five' is not a number"):
        read_cloud(tmp_path / "d.xyz")


def test_ascii_ply_with_fewer_rows_than_header(tmp_path):
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n" + "0 0 0\n" * 3 + "\n" * 10
    )
    with pytest.raises(BadInputError, match="header says 4 vertices but only 3"):
        read_cloud(tmp_path / "a.ply")


def test_missing_xyz(tmp_path):
    (tmp_path / "a.csv").write_text("x,y,intensity\n1,2,3\n")
    with pytest.raises(BadInputError, match="no x, y and z"):
        read_cloud(tmp_path / "a.csv")
    (tmp_path / "b.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "end_header\n0 0\n"
    )
    with pytest.raises(BadInputError, match="b.ply: no x, y and z"):
        read_cloud(tmp_path / "b.ply")


def test_nonfinite_points_are_dropped_counted_and_warned(tmp_path):
    (tmp_path / "a.xyz").write_text("1 2 3 0\nnan 2 3 1\n4 inf 6 2\n7 8 9 3\n")
    with pytest.warns(RuntimeWarning, match="dropped 2 points"):
        cloud = read_cloud(tmp_path / "a.xyz")
    assert cloud.meta["dropped_nonfinite"] == 2
    assert cloud.xyz.tolist() == [[1, 2, 3], [7, 8, 9]]
    assert cloud.intensity.tolist() == [0, 3]  # attributes stay aligned
    (tmp_path / "b.xyz").write_text("nan 2 3\n")
    with pytest.raises(BadInputError, match="no points .1 had NaN"):
        read_cloud(tmp_path / "b.xyz", nonfinite="keep")


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".xyz", ".npz"])
def test_nonfinite_points_kept_in_order_and_written_back(tmp_path, suffix):
    (tmp_path / "a.xyz").write_text("1 2 3 0\nnan 2 3 1\n4 inf 6 2\n7 8 9 3\n")
    cloud = read_cloud(tmp_path / "a.xyz", nonfinite="keep")
    assert cloud.meta["nonfinite"] == 2 and len(cloud) == 4
    assert cloud.intensity.tolist() == [0, 1, 2, 3]
    back = read_cloud(write_cloud(cloud, tmp_path / f"b{suffix}"), nonfinite="keep")
    np.testing.assert_array_equal(back.xyz, cloud.xyz)  # NaN and inf where they were
    assert back.meta["nonfinite"] == 2


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_nonfinite_points_refused_by_las(tmp_path, suffix):
    (tmp_path / "a.xyz").write_text("1 2 3\nnan 2 3\n")
    cloud = read_cloud(tmp_path / "a.xyz", nonfinite="keep")
    with pytest.raises(BadInputError, match="1 points have NaN .* LAS cannot store"):
        write_cloud(cloud, tmp_path / f"b{suffix}")
    assert not list(tmp_path.glob("b*"))


def test_empty_clouds(tmp_path):
    (tmp_path / "a.xyz").write_text("")
    (tmp_path / "b.csv").write_text("x,y,z\n")
    (tmp_path / "c.ply").write_text(
        "ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n"
    )
    for name in ("a.xyz", "b.csv", "c.ply"):
        with pytest.raises(BadInputError, match=f"{name}: the cloud has no points"):
            read_cloud(tmp_path / name)
    with pytest.raises(BadInputError, match="no points"):
        write_cloud(PointCloud(xyz=np.empty((0, 3))), tmp_path / "e.ply")
    assert not (tmp_path / "e.ply").exists()


def test_unknown_suffix_directory_and_missing_path(tmp_path):
    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    with pytest.raises(BadInputError, match="unknown file type '.obj'"):
        read_cloud(tmp_path / "a.obj")
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(BadInputError, match="is a directory"):
        read_cloud(tmp_path / "d.ply")
    with pytest.raises(BadInputError, match="no such file"):
        read_cloud(tmp_path / "missing.las")
    with pytest.raises(BadInputError, match="cannot write e57"):
        write_cloud(PointCloud(xyz=np.zeros((1, 3))), tmp_path / "x.e57")


@pytest.mark.parametrize("suffix", ["ply", "las", "laz", "pcd", "npz", "e57"])
def test_garbage_files(tmp_path, suffix):
    path = tmp_path / f"junk.{suffix}"
    path.write_bytes(b"this is not a point cloud\n" * 10)
    with pytest.raises(BadInputError) as err:
        read_cloud(path)
    assert err.value.path == str(path)


def test_non_integer_labels_are_refused(tmp_path):
    (tmp_path / "a.csv").write_text("x,y,z,label\n1,2,3,0.5\n")
    with pytest.raises(BadInputError, match="whole numbers"):
        read_cloud(tmp_path / "a.csv")


def test_bytes_after_the_ply_data_are_warned_about(tmp_path):
    import warnings

    path = write_cloud(PointCloud(xyz=np.random.default_rng(0).random((20, 3))), tmp_path / "a.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_cloud(path)  # nothing after the data: no warning
    with open(path, "ab") as fh:
        fh.write(b"\0" * 7)
    with pytest.warns(RuntimeWarning, match="7 bytes after the PLY data"):
        cloud = read_cloud(path)
    assert len(cloud) == 20


def test_a_full_disk_while_writing_gives_one_line_and_no_partial_file(tmp_path, monkeypatch):
    import errno

    from pointcrack3d.io import atomic

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    target = tmp_path / "out.csv"
    monkeypatch.setattr(atomic.os, "replace", full)
    with pytest.raises(BadInputError, match="No space left on device") as err:
        atomic.write_csv(target, ["a"], [[1]])
    assert str(target) in str(err.value)
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary copy
