"""Property-based tests: random bytes and damaged headers for every reader, random numbers for
the numeric options. Only the project's own errors may come out, never a traceback."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pointcrack3d.cli import main
from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import PointCrackError
from pointcrack3d.io import read_cloud, write_cloud

#: Formats with a reader and a writer, to damage a valid file of.
WRITABLE = (".ply", ".las", ".laz", ".pcd", ".xyz", ".csv", ".npz")
SETTINGS = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


def _cloud(n: int = 60) -> PointCloud:
    rng = np.random.default_rng(0)
    return PointCloud(
        xyz=rng.random((n, 3)),
        rgb=rng.integers(0, 255, (n, 3), dtype=np.uint8),
        intensity=rng.random(n).astype(np.float32),
        labels=(rng.random(n) < 0.2).astype(np.int32),
    )


def _read_or_refuse(path) -> None:
    """read_cloud either gives a cloud of finite points or raises the project's error."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            cloud = read_cloud(path)
        except PointCrackError as exc:
            assert "\n" not in str(exc)
            return
    assert len(cloud) > 0 and np.isfinite(cloud.xyz).all()


@pytest.mark.parametrize("suffix", [*WRITABLE, ".e57", ".txt", ".pts"])
@SETTINGS
@given(data=st.binary(max_size=2048))
def test_random_bytes_are_read_or_refused(tmp_path, suffix, data):
    path = tmp_path / f"random{suffix}"
    path.write_bytes(data)
    _read_or_refuse(path)


@pytest.mark.parametrize("suffix", WRITABLE)
@SETTINGS
@given(
    edits=st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1, max_size=8),
    cut=st.one_of(st.none(), st.integers(0, 4000)),
)
def test_damaged_files_are_read_or_refused(tmp_path, suffix, edits, cut):
    good = tmp_path / f"good{suffix}"
    if not good.exists():
        write_cloud(_cloud(), good)
    data = bytearray(good.read_bytes())
    for at, value in edits:
        if at < len(data):
            data[at] = value
    if cut is not None:
        data = data[:cut]
    path = tmp_path / f"bad{suffix}"
    path.write_bytes(bytes(data))
    _read_or_refuse(path)


NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.integers(-(2**40), 2**40),
    st.sampled_from(["0", "-1", "1e400", "nan", "abc", ""]),
)
OPTIONS = ("--threshold", "--radius", "--min-points", "--stride", "--tile-points",
           "--descriptor-spacing")  # fmt: skip


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory):
    return write_cloud(_cloud(200), tmp_path_factory.mktemp("scan") / "scan.ply")


@SETTINGS
@given(option=st.sampled_from(OPTIONS), value=NUMBERS)
def test_random_values_of_numeric_options_give_exit_0_or_one_line(
    small_scan, tmp_path_factory, capsys, option, value
):
    out = tmp_path_factory.mktemp("out")
    code = main(["detect", str(small_scan), "-o", str(out), "--no-progress", option, str(value)])
    err = capsys.readouterr().err
    assert code in (0, 1, 2), err
    assert "Traceback" not in err
    if code == 1:
        assert len(err.strip().splitlines()) == 1, err


@SETTINGS
@given(key=st.sampled_from(["epochs", "batch_size", "lr", "seed", "val_fraction", "gamma"]),
       value=NUMBERS)  # fmt: skip
def test_random_training_values_are_taken_or_refused_by_name(key, value):
    from pointcrack3d.config import Config, apply_overrides

    try:
        apply_overrides(Config(), [f"train.{key}={value}"])
    except PointCrackError as exc:
        assert key in str(exc) and "\n" not in str(exc)
