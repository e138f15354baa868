"""Detection block by block equals the whole-scan run; chunked reading and writing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import DetectConfig, DetectionParams, TileConfig
from pointcrack3d.detect import detect_cloud, detection_outputs, resolved_config
from pointcrack3d.errors import ConfigError
from pointcrack3d.io import read_cloud, write_cloud
from pointcrack3d.model.file import ModelBundle, default_model_path, load_model
from pointcrack3d.stream import BlockGrid, _by_key, _row_counts, detect_file, parse_size


class DarkIsCrack(torch.nn.Module):
    """A stand-in network: a point is a crack where its intensity is low."""

    def forward(self, xyz, feats):
        return 40.0 * (0.5 - feats[..., 0])


def _dark_bundle() -> ModelBundle:
    normalizer = {"kind": "minmax", "low": [0.0], "high": [1.0], "scan_scaling": "none"}
    tile = TileConfig(size=0.25, n_points=256, stride=0.25)
    params = DetectionParams(threshold=0.5, radius=0.03, min_points=5)
    return ModelBundle(DarkIsCrack(), ("intensity",), normalizer, tile, detection=params)


def _plane_with_line(offset: float = 0.0) -> PointCloud:
    """A 2 m square at 2 cm spacing whose points within 1.5 cm of the diagonal y = x are
    dark: one straight crack through the corner (1, 1) of 0.5 m blocks."""
    g = np.arange(0.0, 2.0, 0.02) + 0.005
    x, y = np.meshgrid(g, g, indexing="ij")
    xyz = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)]) + offset
    dark = np.abs(xyz[:, 0] - xyz[:, 1]) / np.sqrt(2) < 0.015
    intensity = np.where(dark, 0.1, 0.9).astype(np.float32)
    return PointCloud(xyz=xyz, intensity=intensity)


def _whole(cloud: PointCloud, bundle: ModelBundle):
    return detect_cloud(cloud, bundle, resolved_config(DetectConfig(device="cpu"), bundle))


def _blocks(path, bundle, out, block_size, **kw):
    config = resolved_config(DetectConfig(device="cpu"), bundle)
    outputs = detection_outputs(out, "scan", path.suffix)
    result = detect_file(path, bundle, config, outputs, block_size=block_size, **kw)
    return result, read_cloud(outputs["cloud"], nonfinite="keep")


def test_a_crack_through_a_block_corner_is_one_crack(tmp_path):
    bundle, cloud = _dark_bundle(), _plane_with_line()
    path = write_cloud(cloud, tmp_path / "scan.ply")
    whole = _whole(cloud, bundle)
    result, got = _blocks(path, bundle, tmp_path / "out", 0.5)
    assert result.n_blocks >= 16 and result.side_m == 0.5
    ids = got.fields["crack_id"]
    dark = cloud.intensity < 0.5
    assert set(np.unique(ids[dark])) == {1} and (ids[~dark] == 0).all()
    assert len(result.cracks) == 1 and result.cracks[0].n_points == int(dark.sum())
    np.testing.assert_array_equal(ids, whole.crack_ids)
    np.testing.assert_array_equal(got.fields["crack_prob"], whole.probs)
    assert result.cracks[0].length_m == pytest.approx(whole.cracks[0].length_m, abs=1e-12)


class DarkerThanAroundIsCrack(torch.nn.Module):
    """A stand-in network: a point is a crack where it is darker than its 16 nearest points."""

    def forward(self, xyz, feats):
        return 40.0 * (0.45 - feats[..., 0])


def test_contrast_features_by_blocks_equal_the_whole_scan(tmp_path):
    """The contrast columns come from each point's neighbours: the blocks' halo holds them."""
    normalizer = {"kind": "minmax", "low": [-1.0, -1.0], "high": [1.0, 1.0], "scan_scaling": "none"}
    base = _dark_bundle()
    bundle = ModelBundle(DarkerThanAroundIsCrack(), ("intensity_contrast",), normalizer,
                         base.tile, detection=base.detection)  # fmt: skip
    cloud = _plane_with_line()
    path = write_cloud(cloud, tmp_path / "scan.ply")
    whole = _whole(cloud, bundle)
    result, got = _blocks(path, bundle, tmp_path / "out", 0.5)
    assert result.n_blocks >= 16
    dark = cloud.intensity < 0.5
    assert (whole.crack_ids[dark] == 1).mean() > 0.9 and len(whole.cracks) == 1
    np.testing.assert_array_equal(got.fields["crack_prob"], whole.probs)
    np.testing.assert_array_equal(got.fields["crack_id"], whole.crack_ids)


@pytest.fixture(scope="module")
def shipped():
    return load_model(default_model_path())


@pytest.fixture(scope="module")
def scene_cloud():
    from pointcrack3d.synth import make_scene

    return make_scene("tiny", seed=3).cloud


@pytest.mark.parametrize("suffix,block", [(".ply", 0.5), (".laz", 1.0)])
def test_blocks_give_the_whole_scans_result(tmp_path, shipped, scene_cloud, suffix, block):
    path = write_cloud(scene_cloud, tmp_path / f"scan{suffix}")
    cloud = read_cloud(path, nonfinite="keep")
    whole = _whole(cloud, shipped)
    assert len(whole.cracks) >= 1
    result, got = _blocks(path, shipped, tmp_path / "out", block)
    assert result.n_blocks > 4
    np.testing.assert_array_equal(got.xyz, cloud.xyz)
    np.testing.assert_array_equal(got.rgb, cloud.rgb)
    np.testing.assert_array_equal(got.intensity, cloud.intensity)
    np.testing.assert_array_equal(got.fields["crack_prob"], whole.probs)
    np.testing.assert_array_equal(got.fields["crack_id"], whole.crack_ids)
    assert [c.n_points for c in result.cracks] == [c.n_points for c in whole.cracks]
    for a, b in zip(result.cracks, whole.cracks, strict=True):
        assert a.length_m == pytest.approx(b.length_m, abs=1e-9)
        assert a.width_mean_m == pytest.approx(b.width_mean_m, abs=1e-9)


def test_cracks_measured_in_threads_or_one_by_one_are_the_same(tmp_path, shipped, monkeypatch):
    from pointcrack3d import measure
    from pointcrack3d.synth import make_scene

    path = write_cloud(make_scene("tiny", seed=5).cloud, tmp_path / "scan.ply")
    threaded, _ = _blocks(path, shipped, tmp_path / "a", 0.5)
    assert len(threaded.cracks) >= 2
    monkeypatch.setattr(measure, "_cores", lambda: 1)
    serial, _ = _blocks(path, shipped, tmp_path / "b", 0.5)
    assert serial.cracks == threaded.cracks


def test_the_crack_table_does_not_depend_on_the_order_of_the_points(tmp_path, shipped,
                                                                     monkeypatch):  # fmt: skip
    from pointcrack3d import measure
    from pointcrack3d.synth import make_scene

    monkeypatch.setattr(measure, "MAX_SURFACE", 500)  # the planes take a subset of the surface
    cloud = make_scene("tiny", seed=5).cloud
    perm = np.random.default_rng(0).permutation(len(cloud.xyz))
    a, got_a = _blocks(write_cloud(cloud, tmp_path / "a.ply"), shipped, tmp_path / "a", 0.5)
    b, got_b = _blocks(write_cloud(cloud.subset(perm), tmp_path / "b.ply"), shipped,
                       tmp_path / "b", 0.5)  # fmt: skip
    assert len(a.cracks) >= 2
    np.testing.assert_array_equal(got_b.fields["crack_prob"], got_a.fields["crack_prob"][perm])
    np.testing.assert_array_equal(got_b.fields["crack_id"], got_a.fields["crack_id"][perm])
    assert b.cracks == a.cracks


def test_blocks_keep_points_with_nan_coordinates(tmp_path):
    bundle, cloud = _dark_bundle(), _plane_with_line()
    cloud.xyz[::97] = np.nan
    path = write_cloud(cloud, tmp_path / "scan.ply")
    whole = detect_cloud(read_cloud(path, nonfinite="keep"), bundle, DetectConfig(device="cpu"))
    result, got = _blocks(path, bundle, tmp_path / "out", 0.5)
    assert len(got) == len(cloud) and result.n_nonfinite == len(cloud.xyz[::97])
    assert np.isnan(got.fields["crack_prob"][::97]).all()
    np.testing.assert_array_equal(got.fields["crack_prob"], whole.probs)
    np.testing.assert_array_equal(got.fields["crack_id"], whole.crack_ids)


def test_dask_local_cluster_equals_one_process(tmp_path):
    pytest.importorskip("dask.distributed")
    import os

    from pointcrack3d.stream import dask_client

    bundle, cloud = _dark_bundle(), _plane_with_line(offset=100.0)
    path = write_cloud(cloud, tmp_path / "scan.ply")
    one, got_one = _blocks(path, bundle, tmp_path / "one", 0.5)
    environ = dict(os.environ)
    client = dask_client(None, 2)
    assert dict(os.environ) == environ  # the workers' settings stay theirs
    try:
        assert len(client.scheduler_info()["workers"]) == 2
        many, got_many = _blocks(path, bundle, tmp_path / "many", 0.5, client=client)
        # --dask ADDRESS: a client of a running scheduler, here the local cluster's
        remote = dask_client(client.scheduler.address, None)
        try:
            _, got_remote = _blocks(path, bundle, tmp_path / "remote", 0.5, client=remote)
        finally:
            remote.close()
    finally:
        client.close()
    np.testing.assert_array_equal(got_remote.fields["crack_id"], got_one.fields["crack_id"])
    np.testing.assert_allclose(got_many.fields["crack_prob"], got_one.fields["crack_prob"],
                               rtol=0, atol=1e-6)  # fmt: skip
    np.testing.assert_array_equal(got_many.fields["crack_id"], got_one.fields["crack_id"])
    assert [c.n_points for c in many.cracks] == [c.n_points for c in one.cracks]


def test_a_memory_limit_below_one_tile_is_refused(tmp_path):
    bundle, cloud = _dark_bundle(), _plane_with_line()
    path = write_cloud(cloud, tmp_path / "scan.ply")
    config = resolved_config(DetectConfig(device="cpu"), bundle)
    outputs = detection_outputs(tmp_path / "out", "scan", ".ply")
    with pytest.raises(ConfigError, match="below what one block of one tile needs"):
        detect_file(path, bundle, config, outputs, memory_limit=parse_size("64MB"))
    assert not outputs["cloud"].exists()


def test_cli_memory_limit_too_small_is_one_line(tmp_path, capsys):
    from pointcrack3d.cli import main

    path = write_cloud(_plane_with_line(), tmp_path / "scan.ply")
    code = main(["detect", str(path), "-o", str(tmp_path / "out"), "--memory-limit", "1MB"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "--memory-limit 1 MB" in err[0]


@pytest.mark.parametrize(
    "text,size",
    [("4GB", 4 * 2**30), ("512MB", 512 * 2**20), ("1.5g", int(1.5 * 2**30)), ("1000", 1000)],
)
def test_parse_size(text, size):
    assert parse_size(text) == size


@pytest.mark.parametrize("text", ["", "4XB", "-1GB", "0", "GB"])
def test_parse_size_refuses(text):
    with pytest.raises(ConfigError):
        parse_size(text)


@settings(deadline=None)
@given(
    rows=st.lists(st.tuples(*[st.integers(-(2**40), 2**40)] * 3), min_size=1, max_size=40),
    scale=st.sampled_from([1, 2**12, 2**30]),
)
def test_rows_by_key_are_numpys_unique_rows(rows, scale):
    # small spans take one integer per row; 2**30 times the spans overflow it and fall back
    keys = np.array(rows, np.int64) // (2**40 // scale)
    got_rows, got_counts = _row_counts(keys)
    want_rows, want_counts = np.unique(keys, axis=0, return_counts=True)
    assert got_rows.dtype == np.int64
    assert np.array_equal(got_rows, want_rows) and np.array_equal(got_counts, want_counts)
    # each distinct row once, in that order, with the rows holding it in increasing order
    parts = list(_by_key(keys))
    assert [key for key, _ in parts] == [tuple(map(int, r)) for r in want_rows]
    for key, rows in parts:
        assert np.array_equal(rows, np.flatnonzero((keys == key).all(axis=1)))


@settings(max_examples=40, deadline=None)
@given(
    cubes=st.lists(st.tuples(*[st.integers(-20, 20)] * 3), min_size=1, max_size=30, unique=True),
    side=st.integers(1, 5),
    reach=st.integers(1, 3),
    halo=st.integers(0, 2),
)
def test_block_regions_match_a_brute_force_reference(cubes, side, reach, halo):
    grid = BlockGrid(np.zeros(3), 0.5, side, reach, halo)
    cubes = np.array(cubes, np.int64)
    point, block = grid.regions(cubes)
    got = {(int(p), tuple(map(int, b))) for p, b in zip(point, block, strict=True)}
    want = set()
    ext = reach - 1 + halo
    for p, c in enumerate(cubes):
        # every block within a generous box around the cube, tested one by one
        near = [range(int(v) // side - ext - 2, int(v) // side + ext + 3) for v in c]
        for bx in near[0]:
            for by in near[1]:
                for bz in near[2]:
                    b = np.array([bx, by, bz])
                    if ((b * side - ext <= c) & (c < (b + 1) * side + ext)).all():
                        want.add((p, (bx, by, bz)))
    assert got == want


def test_batch_size_defaults_by_device():
    from pointcrack3d.detect import batch_size_for

    assert batch_size_for(None, torch.device("cpu")) == 8
    assert batch_size_for(None, torch.device("cuda")) == 64
    assert batch_size_for(3, torch.device("cuda")) == 3


def test_cli_runs_blocks_when_the_scan_would_pass_the_limit(tmp_path, scene_cloud, monkeypatch,
                                                            capsys):  # fmt: skip
    import pointcrack3d.stream as stream
    from pointcrack3d.cli import main

    path = write_cloud(scene_cloud, tmp_path / "scan.ply")
    assert main(["detect", str(path), "-o", str(tmp_path / "whole"), "--no-progress"]) == 0
    assert "blocks of" not in capsys.readouterr().out
    # a scan "used to fit": make its whole-scan estimate pass the limit
    monkeypatch.setattr(stream, "WHOLE_BYTES_PER_POINT", 10**6)
    args = ["detect", str(path), "-o", str(tmp_path / "blocks"), "--no-progress",
            "--memory-limit", "2GB"]  # fmt: skip
    assert main(args) == 0
    assert "blocks of" in capsys.readouterr().out
    for name in ("scan.cracks.ply", "scan.cracks.csv", "scan.cracks.geojson"):
        assert (tmp_path / "whole" / name).read_bytes() == (tmp_path / "blocks" / name).read_bytes()
