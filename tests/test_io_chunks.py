"""Chunked reading and writing give what whole-file reading and writing give."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointcrack3d.cloud import PointCloud, concatenate
from pointcrack3d.io import read_cloud, write_cloud
from pointcrack3d.io.chunks import ChunkReader, ChunkWriter, point_count
from pointcrack3d.io.las import LasSummary


def _cloud(seed: int, n: int, rgb16: bool) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-5, 5, (n, 3)) + [5e5, 7e6, 300.0]
    xyz = np.round(xyz, 3)  # LAS stores millimetres
    return PointCloud(
        xyz=xyz,
        rgb=rng.integers(0, 256, (n, 3), dtype=np.uint8),
        intensity=(rng.integers(0, 65536, n) if rgb16 else rng.uniform(0, 1, n)).astype(np.float32),
        labels=rng.integers(0, 2, n).astype(np.int32),
        fields={"return_number": rng.integers(1, 4, n).astype(np.uint8)},
    )


def _same(a: PointCloud, b: PointCloud) -> None:
    np.testing.assert_array_equal(a.xyz, b.xyz)
    for name in ("rgb", "intensity", "labels", "instance"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, name)
    assert sorted(a.fields) == sorted(b.fields)
    for name in a.fields:
        np.testing.assert_array_equal(a.fields[name], b.fields[name], name)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 300),
    chunk=st.integers(1, 120),
    suffix=st.sampled_from([".ply", ".las", ".laz", ".xyz", ".npz", ".pcd"]),
    rgb16=st.booleans(),
)
def test_chunks_read_as_the_whole_file(tmp_path_factory, seed, n, chunk, suffix, rgb16):
    folder = tmp_path_factory.mktemp("chunks")
    path = write_cloud(_cloud(seed, n, rgb16), folder / f"c{suffix}")
    whole = read_cloud(path, nonfinite="keep")
    reader = ChunkReader(path, chunk)
    assert reader.n == n
    assert point_count(path) == (n if suffix in (".ply", ".las", ".laz") else None)
    seen = np.concatenate(list(reader.survey()))
    np.testing.assert_array_equal(seen, whole.xyz)
    parts = list(reader)
    assert all(len(p) <= chunk for p in parts)
    _same(concatenate(parts), whole)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 300),
    chunk=st.integers(1, 120),
    suffix=st.sampled_from([".ply", ".las", ".laz", ".npz"]),
    rgb16=st.booleans(),
)
def test_chunks_write_as_the_whole_cloud(tmp_path_factory, seed, n, chunk, suffix, rgb16):
    folder = tmp_path_factory.mktemp("write")
    cloud = _cloud(seed, n, rgb16)
    whole = read_cloud(write_cloud(cloud, folder / f"whole{suffix}"))
    writer = ChunkWriter(folder / f"parts{suffix}", n, LasSummary.of(cloud))
    for lo in range(0, n, chunk):
        writer.write(cloud.subset(slice(lo, lo + chunk)))
    _same(read_cloud(writer.close()), whole)


def test_an_aborted_writer_leaves_nothing(tmp_path):
    cloud = _cloud(0, 50, False)
    target = tmp_path / "out.ply"
    writer = ChunkWriter(target, 50, None)
    writer.write(cloud.subset(slice(0, 20)))
    writer.abort()
    assert list(tmp_path.iterdir()) == []


def test_a_short_write_is_refused_and_leaves_nothing(tmp_path):
    from pointcrack3d.errors import BadInputError

    cloud = _cloud(0, 50, False)
    writer = ChunkWriter(tmp_path / "out.laz", 50, LasSummary.of(cloud))
    writer.write(cloud.subset(slice(0, 20)))
    with pytest.raises(BadInputError, match="20 points written of 50"):
        writer.close()
    assert list(tmp_path.iterdir()) == []


def test_laz_compressed_on_every_core_has_the_bytes_of_one(tmp_path, monkeypatch):
    import laspy

    import pointcrack3d.io.las as las

    cloud = _cloud(3, 120_000, False)  # more than two of LAZ's chunks of 50,000 points
    assert las.laz_backend() == laspy.LazBackend.LazrsParallel

    def written(name: str) -> tuple[bytes, bytes]:
        whole = write_cloud(cloud, tmp_path / f"{name}.laz")
        writer = ChunkWriter(tmp_path / f"{name}-parts.laz", len(cloud), LasSummary.of(cloud))
        for lo in range(0, len(cloud), 33_333):
            writer.write(cloud.subset(slice(lo, lo + 33_333)))
        return whole.read_bytes(), writer.close().read_bytes()

    parallel = written("parallel")
    asked = []
    monkeypatch.setattr(las, "laz_backend", lambda: asked.append(1) or laspy.LazBackend.Lazrs)
    assert written("serial") == parallel and len(asked) == 2
