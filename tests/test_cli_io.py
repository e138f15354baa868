"""The ``info`` and ``convert`` commands, through ``main([...])`` and the files they write."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.cli import main
from pointcrack3d.cloud import PointCloud
from pointcrack3d.io import read_cloud, write_cloud


@pytest.fixture
def grid_ply(tmp_path):
    g = np.stack(np.meshgrid(np.arange(10), np.arange(10), [0.0]), -1).reshape(-1, 3) * 0.01
    n = len(g)
    cloud = PointCloud(xyz=g + [5e5, 7e6, 0], rgb=np.full((n, 3), 7, np.uint8),
                       labels=(np.arange(n) % 4 == 0).astype(np.int32),
                       fields={"scalar_Foo": np.arange(n, dtype=np.float32)})  # fmt: skip
    return write_cloud(cloud, tmp_path / "grid.ply")


def test_info_reports_counts_spacing_and_fields(grid_ply, capsys):
    assert main(["info", str(grid_ply)]) == 0
    out = capsys.readouterr().out
    assert "points     100" in out
    assert "spacing    0.01 " in out  # 1 cm grid
    assert "rgb        yes: red 7 to 7 (1-99%: 7 to 7)" in out and "intensity  no" in out
    assert "labels     yes (0: 75, 1: 25)" in out
    assert "scalar_Foo (float32)" in out
    assert "bounds min 500000.0000 7000000.0000 0.0000" in out


def test_info_bad_file_exit_1_and_others_still_reported(grid_ply, tmp_path, capsys):
    assert main(["info", str(tmp_path / "nope.ply"), str(grid_ply)]) == 1
    captured = capsys.readouterr()
    assert "nope.ply: no such file" in captured.err
    assert "points     100" in captured.out


@pytest.mark.parametrize("suffix", ["las", "laz", "pcd", "csv", "npz", "ply"])
def test_convert_keeps_all_fields(grid_ply, tmp_path, suffix):
    out = tmp_path / f"out.{suffix}"
    assert main(["convert", str(grid_ply), str(out)]) == 0
    a, b = read_cloud(grid_ply), read_cloud(out)
    assert np.abs(a.xyz - b.xyz).max() < 1e-6
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.labels, b.labels)
    assert np.array_equal(a.fields["scalar_Foo"], b.fields["scalar_Foo"])


def test_convert_refuses_overwrite_then_overwrites(grid_ply, tmp_path, capsys):
    out = tmp_path / "out.las"
    out.write_bytes(b"old")
    assert main(["convert", str(grid_ply), str(out)]) == 1
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"old"
    assert main(["convert", str(grid_ply), str(out), "--overwrite"]) == 0
    assert len(read_cloud(out)) == 100


def test_convert_with_field_mapping_flags(tmp_path):
    src = tmp_path / "scan.txt"
    src.write_text("1 2 3 9 0\n4 5 6 8 1\n")
    mask = tmp_path / "mask.npy"
    np.save(mask, np.array([True, False]))
    out = tmp_path / "scan.ply"
    args = ["convert", str(src), str(out), "--columns", "x,y,z,refl,crack",
            "--intensity-field", "refl", "--labels-file", str(mask)]  # fmt: skip
    assert main(args) == 0
    cloud = read_cloud(out)
    assert cloud.intensity.tolist() == [9, 8]
    assert cloud.labels.tolist() == [1, 0]
    assert cloud.fields["crack"].tolist() == [0, 1]  # the file's own column is kept


def test_help_and_usage_exit_codes(capsys):
    for argv in (["--help"], ["info", "--help"], ["convert", "--help"]):
        assert main(argv) == 0
    assert "--label-field" in capsys.readouterr().out
    assert main(["convert", "only-one.ply"]) == 2
    assert main(["info"]) == 2
    assert main(["info", "x.ply", "--bogus"]) == 2


def test_convert_bad_input_exit_1(tmp_path, capsys):
    (tmp_path / "a.csv").write_text("1,2,3\n4,5\n")
    assert main(["convert", str(tmp_path / "a.csv"), str(tmp_path / "b.ply")]) == 1
    assert "line 2: expected 3 values, found 2" in capsys.readouterr().err
    assert not (tmp_path / "b.ply").exists()


@pytest.mark.parametrize("second", ["b/grid.ply", "grid.laz"])
def test_detect_refuses_two_scans_with_the_same_outputs_before_any_work(
    grid_ply, tmp_path, capsys, second
):
    other = tmp_path / second
    other.parent.mkdir(exist_ok=True)
    write_cloud(read_cloud(grid_ply), other)
    out = tmp_path / "out"
    argv = ["detect", str(grid_ply), str(other), "-o", str(out), "--overwrite", "--no-progress"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert str(grid_ply) in err and str(other) in err and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())  # nothing was written


@pytest.mark.parametrize("where", ["/proc/pointcrack3d-out", "/sys/pointcrack3d-out", "FILE/sub"])
def test_detect_refuses_an_output_folder_it_cannot_write_before_any_work(grid_ply, capsys, where):
    out = where.replace("FILE", str(grid_ply))
    argv = ["detect", str(grid_ply), "-o", out, "--no-progress"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "cannot write outputs" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_synth_and_convert_refuse_an_unwritable_output(grid_ply, capsys):
    for argv in (
        ["synth", "/proc/pointcrack3d-out/x.ply"],
        ["convert", str(grid_ply), "/proc/pointcrack3d-out/x.laz"],
    ):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert "cannot write" in err and "Traceback" not in err, argv


def test_each_scan_records_its_own_configuration(tmp_path):
    from pointcrack3d.config import load_config
    from pointcrack3d.synth import make_scene

    scene = make_scene("tiny", seed=3)
    grid = write_cloud(scene.cloud, tmp_path / "grid.ply")
    other = write_cloud(scene.cloud, tmp_path / "other.ply")
    out = tmp_path / "out"
    assert main(["detect", str(grid), "-o", str(out), "--no-progress"]) == 0
    first = (out / "grid.cracks.config.yaml").read_text()
    assert main(["detect", str(other), "-o", str(out), "--no-progress", "--threshold", "0.3"]) == 0
    assert (out / "grid.cracks.config.yaml").read_text() == first  # not overwritten
    assert load_config(out / "other.cracks.config.yaml").detect.threshold == 0.3
    assert not (out / "detect.config.yaml").exists()


def test_detect_refuses_an_unknown_output_format_before_any_work(grid_ply, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["detect", str(grid_ply), "-o", str(out), "--format", "xyzzy"]) == 1
    err = capsys.readouterr().err
    assert "xyzzy" in err and "Traceback" not in err
    assert not out.exists()


@pytest.fixture(scope="module")
def tiny_scan(tmp_path_factory):
    from pointcrack3d.synth import make_scene

    return write_cloud(make_scene("tiny", seed=3).cloud, tmp_path_factory.mktemp("s") / "t.ply")


def _outputs(out):
    names = ("t.cracks.ply", "t.cracks.csv", "t.cracks.json", "t.cracks.geojson",
             "t.cracks.dxf", "t.cracks.config.yaml")  # fmt: skip
    return [out / n for n in names]


def test_a_rerun_completes_outputs_a_stopped_run_left_and_removes_its_temporary_files(
    tiny_scan, tmp_path, capsys
):
    out = tmp_path / "out"
    assert main(["detect", str(tiny_scan), "-o", str(out), "--no-progress"]) == 0
    want = {p.name: p.read_bytes() for p in _outputs(out) if p.suffix != ".yaml"}
    # As a run stopped after writing the cloud and the table would leave them:
    (out / "t.cracks.config.yaml").unlink()
    (out / "t.cracks.dxf").unlink()
    (out / ".t.cracks.dxf.abc123.part.dxf").write_bytes(b"half")
    capsys.readouterr()
    assert main(["detect", str(tiny_scan), "-o", str(out), "--no-progress"]) == 0
    assert "completing the outputs" in capsys.readouterr().out
    assert all(p.is_file() for p in _outputs(out))
    assert not list(out.glob(".*part*"))
    assert (out / "t.cracks.csv").read_bytes() == want["t.cracks.csv"]
    # A complete set is not replaced without --overwrite.
    assert main(["detect", str(tiny_scan), "-o", str(out), "--no-progress"]) == 1
    assert "exists" in capsys.readouterr().err


def test_detect_killed_at_any_moment_leaves_outputs_a_rerun_completes(tiny_scan, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    reference = tmp_path / "reference"
    assert main(["detect", str(tiny_scan), "-o", str(reference), "--no-progress"]) == 0
    want = (reference / "t.cracks.csv").read_bytes()
    argv = [sys.executable, "-m", "pointcrack3d", "detect", str(tiny_scan), "--no-progress"]
    for delay in (1.0, 2.0, 2.5, 3.0):
        out = tmp_path / f"killed-{delay}"
        child = subprocess.Popen([*argv, "-o", str(out)], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)  # fmt: skip
        time.sleep(delay)
        child.send_signal(signal.SIGKILL)
        child.wait()
        if (out / "t.cracks.config.yaml").exists():  # it had finished: nothing to complete
            assert all(p.is_file() for p in _outputs(out)), delay
            continue
        done = subprocess.run([*argv, "-o", str(out)], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        assert all(p.is_file() for p in _outputs(out)), delay
        assert not list(out.glob(".*part*")), delay
        assert (out / "t.cracks.csv").read_bytes() == want, delay


def test_detect_keeps_points_with_nan_coordinates_in_input_order(tiny_scan, tmp_path, capsys):
    clean = read_cloud(tiny_scan)
    bad = np.arange(0, len(clean), 97)  # every 97th point loses its coordinates
    xyz = clean.xyz.copy()
    xyz[bad, 0] = np.nan
    xyz[bad[::2], 2] = np.inf
    cloud = PointCloud(xyz=xyz, rgb=clean.rgb, intensity=clean.intensity, labels=clean.labels)
    broken = write_cloud(cloud, tmp_path / "t.ply")
    out = tmp_path / "out"
    assert main(["detect", str(broken), "-o", str(out), "--no-progress"]) == 0
    assert f"{len(bad)} points with NaN or infinite coordinates kept" in capsys.readouterr().out
    got = read_cloud(out / "t.cracks.ply", nonfinite="keep")
    assert len(got) == len(clean)
    np.testing.assert_array_equal(got.xyz, xyz)  # every input point, in input order
    assert np.isnan(got.fields["crack_prob"][bad]).all()
    assert (got.fields["crack_id"][bad] == 0).all()
    assert np.isfinite(np.delete(got.fields["crack_prob"], bad)).all()
    # evaluate with a labels file aligned with the input scan
    labels = tmp_path / "mask.npy"
    np.save(labels, clean.labels.astype(bool))
    assert main(["evaluate", str(out / "t.cracks.ply"), "--labels-file", str(labels)]) == 0
    assert f"warning: {out / 't.cracks.ply'}: dropped {len(bad)} points" in capsys.readouterr().err
    # LAS cannot store them: refused in one line, before the network runs
    assert main(["detect", str(broken), "-o", str(tmp_path / "las"), "--format", "las"]) == 1
    err = capsys.readouterr().err
    assert "cannot store" in err and "Traceback" not in err
    assert not list((tmp_path / "las").glob("*.las"))


def test_info_on_a_model_file_lists_its_features_training_ranges(capsys):
    from pointcrack3d.model.file import default_model_path

    assert main(["info", str(default_model_path())]) == 0
    out = capsys.readouterr().out
    assert "kind       network" in out and "per-scan   robust" in out
    assert "trained on intensity 0 to 1" in out and "detection  Δ_H 0.53" in out
    assert main(["info", "rock"]) == 0  # a shipped model by its name
    out = capsys.readouterr().out
    assert "rock_model.safetensors" in out and "per-scan   none" in out and "Δ_H 0.51" in out
    assert main(["info", "missing.safetensors"]) == 1
    assert "no such model file" in capsys.readouterr().err


def test_shipped_models_by_name_and_files_first(tmp_path, monkeypatch):
    from pathlib import Path

    from pointcrack3d.errors import ModelFileError
    from pointcrack3d.model.file import default_model_path, load_model, model_path

    assert model_path(None) == model_path("default") == default_model_path()
    assert model_path("rock").name == "rock_model.safetensors" and model_path("rock").is_file()
    assert load_model("rock").normalizer != load_model().normalizer
    monkeypatch.chdir(tmp_path)
    (tmp_path / "rock").write_text("not a model")  # a file of that name is the file
    assert model_path("rock") == Path("rock")
    with pytest.raises(ModelFileError, match="not a safetensors model file"):
        load_model("rock")
