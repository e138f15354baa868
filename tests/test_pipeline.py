"""End to end through the CLI: train, resume, detect, evaluate, on tiny simulated scans."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from pointcrack3d.cli import main
from pointcrack3d.cloud import PointCloud
from pointcrack3d.cluster import cluster_cracks
from pointcrack3d.config import Config, DetectionParams, apply_overrides, load_config
from pointcrack3d.io import read_cloud, write_cloud
from pointcrack3d.model.file import load_model

SMALL = [
    "tile.n_points=256",
    "tile.min_points=64",
    "model.width=0.125",
    "model.features=rgb,intensity,local",
    "model.n_centroids=256,64,16,8",
    "train.augment_copies=1",
    "train.batch_size=4",
    "train.threads=1",
]


def _detect(scan, out, model, *extra: str) -> int:
    """Exit code of ``pointcrack3d detect SCAN -o OUT --model MODEL [extra]``."""
    argv = ["detect", str(scan), "-o", str(out), "--model", str(model), "--no-progress"]
    return main(argv + list(extra))


def _set_args(values):
    out = []
    for v in values:
        out += ["--set", v]
    return out


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    from pointcrack3d.synth import make_scene

    folder = tmp_path_factory.mktemp("scan")
    scene = make_scene("tiny", seed=3)
    return write_cloud(scene.cloud, folder / "scan.ply")


@pytest.fixture(scope="module")
def trained(scan, tmp_path_factory):
    run = tmp_path_factory.mktemp("run") / "run"
    code = main(
        ["train", str(scan), "-o", str(run), "--epochs", "2", "--no-progress"] + _set_args(SMALL)
    )
    assert code == 0
    return run


def test_train_writes_the_run_folder(trained):
    for name in ("model.safetensors", "last.safetensors", "last.ckpt", "log.csv", "config.yaml"):
        assert (trained / name).is_file(), name
    rows = list(csv.DictReader(open(trained / "log.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert all(np.isfinite(float(r["train_loss"])) for r in rows)
    bundle = load_model(trained / "model.safetensors")
    assert bundle.tile.n_points == 256 and bundle.features == ("rgb", "intensity", "local")
    # the kept model is the epoch with the best F1 at its own best threshold; Δ_H and Δ_p are
    # then chosen around that threshold for the crack-wise F1 on the validation scans
    best = max(rows, key=lambda r: float(r["val_best_f1"]))
    assert bundle.meta["epoch"] == int(best["epoch"])
    cal = bundle.meta["calibration"]
    assert cal["tile_threshold"] == float(best["val_threshold"]) and cal["val_cracks"] >= 1
    d = bundle.detection
    h, dp, ds, r, n = d.threshold, d.min_mean_prob, d.seed_threshold, d.radius, d.min_points
    if cal["point_f1"] > 0:  # some choice found crack points: one of the grid's
        assert abs(h - cal["tile_threshold"]) <= 0.08 + 1e-9 and (dp == 0 or h < dp <= h + 0.12)
        assert ds == 0 or h < ds <= h + 0.05 + 1e-9
        assert r in (0.04, 0.03, 0.02) and n in (20, 10, 5, 50, 100)
        assert d.join_gap in (0.0, 0.1, 0.2)
    else:  # nothing found on validation: the tile threshold, the paper's Δ_r and Δ_n, no Δ_S
        assert (h, dp, ds, r, n) == (cal["tile_threshold"], 0.0, 0.0, 0.04, 20)


def test_calibrating_again_keeps_the_tile_threshold_as_centre(scan, trained):
    from pointcrack3d.calibrate import calibrate_detection
    from pointcrack3d.dataset import validation_clouds

    bundle = load_model(trained / "model.safetensors")
    first = bundle.meta["calibration"]["tile_threshold"]
    bundle.meta["tile_threshold"] = 0.9  # superseded by the calibration's own centre
    config = apply_overrides(Config(), SMALL)
    params, record = calibrate_detection(
        bundle, validation_clouds([read_cloud(scan)], config), config
    )
    assert record["tile_threshold"] == first
    assert abs(params.threshold - first) <= 0.08 + 1e-9


def test_calibrate_writes_a_copy_that_detect_uses(scan, trained, tmp_path, capsys):
    from pointcrack3d.calibrate import calibrate_detection
    from pointcrack3d.dataset import crack_instances
    from pointcrack3d.synth import make_scene

    # A whole scan the model has not seen, its labels only (the instances come from them).
    other = make_scene("tiny", seed=4).cloud
    other.instance = None
    held_out = write_cloud(other, tmp_path / "other.ply")
    source = trained / "model.safetensors"
    before = source.read_bytes()
    out = tmp_path / "calibrated.safetensors"
    argv = ["calibrate", str(held_out), "--model", str(source), "-o", str(out), "--stride", "0.25"]
    argv += ["--tile-points", "384"]
    assert main(argv + _set_args(SMALL)) == 0
    assert "calibrated model" in capsys.readouterr().out
    assert source.read_bytes() == before  # the model given is left as it was
    got = load_model(out)
    original = load_model(source)
    for key, value in original.model.state_dict().items():
        assert torch.equal(got.model.state_dict()[key], value), key
    # The same values as calibrate_detection on that scan, at that stride, which is recorded
    config = apply_overrides(Config(), SMALL + ["detect.stride=0.25", "detect.n_points=384"])
    reference = read_cloud(held_out)
    reference.instance = crack_instances(reference)
    want, _ = calibrate_detection(original, [reference], config)
    assert got.detection == want and (want.stride, want.n_points) == (0.25, 384)
    assert got.meta["calibrated_on"] == [str(held_out)]
    assert got.meta["calibration"]["val_cracks"] == len(np.unique(reference.instance)) - 1
    # detect takes Δ_H, Δ_r, Δ_S, Δ_p, the stride and the points per tile from it
    assert _detect(scan, tmp_path / "det", out) == 0
    used = load_config(tmp_path / "det" / "scan.cracks.config.yaml").detect
    assert (used.threshold, used.radius, used.stride) == (want.threshold, want.radius, 0.25)
    assert (used.n_points, used.min_points) == (384, want.min_points)
    assert (used.split_angle, used.seed_threshold) == (want.split_angle, want.seed_threshold)
    # calibrating the calibrated model again keeps its tiling unless told otherwise
    again = tmp_path / "again.safetensors"
    argv_again = ["calibrate", str(held_out), "--model", str(out), "-o", str(again)]
    assert main(argv_again + _set_args(SMALL)) == 0
    assert "stride 0.25 m, 384 points per tile" in capsys.readouterr().out
    assert (load_model(again).detection.stride, load_model(again).detection.n_points) == (0.25, 384)
    assert main(argv_again + ["--tile-points", "256", "--overwrite"] + _set_args(SMALL)) == 0
    assert (load_model(again).detection.stride, load_model(again).detection.n_points) == (0.25, 256)
    # --min-points keeps Δ_n fixed instead of choosing it
    assert main(argv_again + ["--min-points", "7", "--overwrite"] + _set_args(SMALL)) == 0
    assert "Δ_n 7," in capsys.readouterr().out and load_model(again).detection.min_points == 7
    # --split-angle keeps the trace splitting fixed (0: off) instead of choosing it
    assert main(argv_again + ["--split-angle", "0", "--overwrite"] + _set_args(SMALL)) == 0
    assert "no trace splitting" in capsys.readouterr().out
    assert load_model(again).detection.split_angle == 0.0
    assert "split_angles" not in load_model(again).meta["calibration"]  # nothing to choose
    # the point F1 slack asked for is recorded; a floor no choice reaches is said
    argv_slack = ["--point-f1-slack", "0", "--join-gap", "0.1", "--overwrite"]
    assert main(argv_again + argv_slack + _set_args(SMALL)) == 0
    asked = load_model(again).meta["calibration"]
    assert asked["point_f1_slack"] == 0.0 and load_model(again).detection.join_gap == 0.1
    printed = capsys.readouterr().out
    missed = asked["point_f1"] < asked["best_threshold_f1"]
    assert ("no choice kept the point F1 within 0 of the best" in printed) == missed
    # an existing output is not replaced without --overwrite; a scan without labels is an error
    assert main(argv) == 1
    assert "exists" in capsys.readouterr().err
    other.labels = None
    bare = write_cloud(other, tmp_path / "bare.ply")
    assert main(["calibrate", str(bare), "--model", str(source), "-o", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert "bare.ply" in err and "labels" in err and "Traceback" not in err


def test_detection_values_of_a_model_without_its_own_are_the_papers(trained):
    from dataclasses import replace

    from pointcrack3d.config import DetectConfig, DetectionParams
    from pointcrack3d.detect import detection_params

    bundle = replace(load_model(trained / "model.safetensors"), detection=None)
    got = detection_params(DetectConfig(), bundle)
    assert got == DetectionParams() and (got.threshold, got.radius, got.min_points) == (
        0.59,
        0.04,
        20,
    )
    assert (got.min_mean_prob, got.seed_threshold, got.split_angle) == (0.0, 0.0, 0.0)
    # given values win over the model's and the paper's
    bundle = replace(bundle, detection=DetectionParams(min_points=15))
    assert detection_params(DetectConfig(), bundle).min_points == 15
    assert detection_params(DetectConfig(min_points=5), bundle).min_points == 5


def test_descriptor_spacing_at_detection_and_calibration(scan, trained, tmp_path, capsys):
    from dataclasses import replace

    from pointcrack3d.config import DetectConfig
    from pointcrack3d.detect import resolved_config, with_descriptor_spacing
    from pointcrack3d.errors import ConfigError
    from pointcrack3d.model.file import save_model

    source = trained / "model.safetensors"
    bundle = load_model(source)
    assert bundle.tile.descriptor_spacing is None
    assert resolved_config(DetectConfig(), bundle).descriptor_spacing == 0.0
    # --descriptor-spacing gives what a model file carrying that spacing gives
    thinned = replace(bundle, tile=replace(bundle.tile, descriptor_spacing=0.02))
    carried = save_model(thinned, tmp_path / "thinned.safetensors")
    assert _detect(scan, tmp_path / "a", source, "--descriptor-spacing", "0.02") == 0
    assert _detect(scan, tmp_path / "b", carried) == 0
    assert _detect(scan, tmp_path / "c", carried, "--descriptor-spacing", "0") == 0
    assert _detect(scan, tmp_path / "d", source) == 0
    got = {k: read_cloud(tmp_path / k / "scan.cracks.ply").fields["crack_prob"] for k in "abcd"}
    np.testing.assert_array_equal(got["a"], got["b"])
    np.testing.assert_array_equal(got["c"], got["d"])  # 0: every point, as the model was trained
    assert not np.array_equal(got["a"], got["d"])
    assert load_config(tmp_path / "a" / "scan.cracks.config.yaml").detect.descriptor_spacing == 0.02
    assert load_config(tmp_path / "b" / "scan.cracks.config.yaml").detect.descriptor_spacing == 0.02
    # calibrate with it writes a copy that keeps it; the network is unchanged
    out = tmp_path / "cal.safetensors"
    argv = ["calibrate", str(scan), "--model", str(source), "-o", str(out)]
    assert main(argv + ["--descriptor-spacing", "0.02"] + _set_args(SMALL)) == 0
    capsys.readouterr()
    cal = load_model(out)
    assert (
        cal.tile.descriptor_spacing == 0.02 and load_model(source).tile.descriptor_spacing is None
    )
    for key, value in bundle.model.state_dict().items():
        assert torch.equal(cal.model.state_dict()[key], value), key
    assert with_descriptor_spacing(thinned, 0).tile.descriptor_spacing is None
    assert with_descriptor_spacing(thinned, None) is thinned
    with pytest.raises(ConfigError, match="descriptor_spacing"):
        with_descriptor_spacing(bundle, -1.0)
    assert _detect(scan, tmp_path / "e", source, "--descriptor-spacing", "-1") == 1
    assert "descriptor_spacing" in capsys.readouterr().err


def test_fine_tuning_starts_from_the_model_given(scan, trained, tmp_path):
    source = trained / "model.safetensors"
    original = load_model(source)
    run = tmp_path / "tuned"
    # lr 0: the weights stay the model's (batch-norm statistics still move); the config's own
    # tile and network settings (the defaults here, not SMALL) give way to the model's.
    argv = ["train", str(scan), "-o", str(run), "--init", str(source), "--epochs", "1"]
    assert main(argv + ["--no-progress", "--set", "train.lr=0", "--set", "train.threads=1"]) == 0
    tuned = load_model(run / "model.safetensors")
    assert tuned.tile == original.tile and tuned.model.config == original.model.config
    assert tuned.normalizer == original.normalizer
    params = dict(original.model.named_parameters())
    for key, value in tuned.model.named_parameters():
        assert torch.equal(value, params[key]), key
    assert tuned.meta["init"]["path"] == str(source)
    assert (run / "init.safetensors").read_bytes() == source.read_bytes()
    assert load_config(run / "config.yaml").tile == original.tile
    # a file that is not a model: a clear error, and no run folder content
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"junk")
    argv = ["train", str(scan), "-o", str(tmp_path / "b"), "--init", str(bad), "--no-progress"]
    assert main(argv) == 1
    assert not (tmp_path / "b" / "init.safetensors").exists()


def test_detection_tiles_take_the_points_per_tile_asked_for(scan, trained, monkeypatch):
    import pointcrack3d.tiling as tiling
    from pointcrack3d.detect import predict_cloud
    from pointcrack3d.errors import ConfigError

    bundle = load_model(trained / "model.safetensors")
    cloud = read_cloud(scan)
    own = predict_cloud(cloud, bundle)
    np.testing.assert_array_equal(predict_cloud(cloud, bundle, n_points=256), own)  # the model's
    seen = []
    real = tiling.iter_tiles
    monkeypatch.setattr(
        tiling, "iter_tiles", lambda xyz, cfg, **kw: seen.append(cfg) or real(xyz, cfg, **kw)
    )
    denser = predict_cloud(cloud, bundle, n_points=512)
    assert [c.n_points for c in seen] == [512] and seen[0].size == bundle.tile.size
    assert denser.shape == own.shape and not np.array_equal(denser, own)
    for bad in (0, 2.5, True):
        with pytest.raises(ConfigError, match="n_points"):
            predict_cloud(cloud, bundle, n_points=bad)


def test_resume_reaches_the_same_weights(scan, tmp_path):
    from pointcrack3d.train import train_model

    cloud = read_cloud(scan)
    config = apply_overrides(Config(), SMALL + ["train.epochs=2"])
    full = train_model([cloud], config, tmp_path / "full")
    train_model([cloud], config, tmp_path / "part", stop_after=1)
    rows = list(csv.DictReader(open(tmp_path / "part" / "log.csv")))
    assert len(rows) == 1
    assert (
        main(["train", str(scan), "-o", str(tmp_path / "part"), "--resume", "--no-progress"]) == 0
    )
    a = load_model(full).model.state_dict()
    b = load_model(tmp_path / "part" / "last.safetensors").model.state_dict()
    c = load_model(tmp_path / "full" / "last.safetensors").model.state_dict()
    for key in a:
        assert torch.equal(b[key], c[key]), key
    # The checkpoint holds the weights the file does.
    state = torch.load(tmp_path / "part" / "last.ckpt", weights_only=True)
    for key, value in b.items():
        assert torch.equal(state["model"][key], value), key


def test_runs_killed_before_a_checkpoint_or_while_writing_one(scan, tmp_path, capsys):
    from pointcrack3d.train import train_model

    cloud = read_cloud(scan)
    config = apply_overrides(Config(), SMALL + ["train.epochs=2"])
    # Killed before the first checkpoint: a fresh run starts over in the same folder.
    early = tmp_path / "early"
    early.mkdir()
    (early / "config.yaml").write_text("train: {}\n")
    (early / "log.csv").write_text("epoch\n")
    (early / ".model.safetensors.x1.part.safetensors").write_bytes(b"half")
    train_model([cloud], config, early, stop_after=1)
    assert (early / "last.ckpt").is_file()
    # A folder with anything else in it is still refused.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    assert main(["train", str(scan), "-o", str(tmp_path / "mine"), "--no-progress"]) == 1
    assert "not empty" in capsys.readouterr().err
    # Killed after logging epoch 2 but before its checkpoint: resumed, epoch 2 is logged once.
    with open(early / "log.csv", "a") as fh:
        fh.write("2" + ",0" * 9 + "\n")
    train_model([cloud], config, early, resume=True)
    epochs = [r["epoch"] for r in csv.DictReader(open(early / "log.csv"))]
    assert epochs == ["1", "2"]
    # A truncated or foreign checkpoint: one line naming it.
    ckpt = early / "last.ckpt"
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    assert main(["train", str(scan), "-o", str(early), "--resume", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "last.ckpt" in err and "not a checkpoint" in err and "Traceback" not in err


def test_detect_labels_every_point_in_order(scan, trained, tmp_path):
    out = tmp_path / "out"
    assert _detect(scan, out, trained / "model.safetensors", "--threshold", "0.3") == 0
    cloud = read_cloud(scan)
    labelled = read_cloud(out / "scan.cracks.ply")
    assert len(labelled) == len(cloud)
    np.testing.assert_allclose(labelled.xyz, cloud.xyz, atol=1e-9)
    np.testing.assert_array_equal(labelled.rgb, cloud.rgb)
    np.testing.assert_array_equal(labelled.labels, cloud.labels)
    prob = labelled.fields["crack_prob"]
    ids = labelled.fields["crack_id"]
    assert prob.dtype == np.float32 and ((prob >= 0) & (prob <= 1)).all()
    assert ids.dtype == np.int32
    table = json.loads((out / "scan.cracks.json").read_text())
    assert len(table) == len(np.unique(ids[ids > 0]))
    assert (out / "scan.cracks.csv").is_file()
    resolved = load_config(out / "scan.cracks.config.yaml").detect
    assert resolved.threshold == 0.3
    own = load_model(trained / "model.safetensors").detection
    assert (resolved.min_mean_prob, resolved.min_points) == (own.min_mean_prob, own.min_points)
    assert resolved.radius == own.radius
    # --seed-threshold and --radius reach the clustering: the ids are cluster_cracks' own
    seeded = tmp_path / "seeded"
    args = ["--threshold", "0.3", "--set", "detect.seed_threshold=0.6", "--radius", "0.03"]
    args += ["--set", "detect.split_angle=30"]
    assert _detect(scan, seeded, trained / "model.safetensors", *args) == 0
    used = load_config(seeded / "scan.cracks.config.yaml").detect
    assert (used.threshold, used.seed_threshold, used.radius) == (0.3, 0.6, 0.03)
    assert used.split_angle == 30.0 and resolved.split_angle == own.split_angle
    got = read_cloud(seeded / "scan.cracks.ply").fields
    expect = cluster_cracks(
        cloud.xyz,
        got["crack_prob"],
        DetectionParams(0.3, 0.03, used.min_points, used.min_mean_prob, 0.6, 30.0),
    )
    np.testing.assert_array_equal(got["crack_id"], expect)
    # Δ_H = 0.01 makes every point a crack point; Δ_p = 1 then keeps no cluster, Δ_p = 0 all
    for dp, found in (("0", True), ("1.0", False)):
        args = ["--threshold", "0.01", "--set", "detect.seed_threshold=0"]
        args += ["--set", f"detect.min_mean_prob={dp}"]
        assert _detect(scan, tmp_path / dp, trained / "model.safetensors", *args) == 0
        ids = read_cloud(tmp_path / dp / "scan.cracks.ply").fields["crack_id"]
        assert bool(ids.any()) is found
    # outputs are not overwritten without --overwrite
    assert _detect(scan, out, trained / "model.safetensors") == 1
    assert main(["evaluate", str(out / "scan.cracks.ply"), "-o", str(out / "metrics")]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["alpha"] == 0.5 and 0 <= metrics["cr_det"] <= 1
    with open(out / "metrics.real-cracks.csv", newline="") as fh:
        real = list(csv.DictReader(fh))
    assert len(real) == metrics["n_true"]
    assert sum(int(r["detected"]) for r in real) == metrics["n_detected"]
    # a second run stops at the first existing target and writes nothing
    (out / "metrics.json").unlink()
    assert main(["evaluate", str(out / "scan.cracks.ply"), "-o", str(out / "metrics")]) == 1
    assert not (out / "metrics.json").exists()


def test_detect_on_a_scan_without_cracks_gives_an_empty_table(trained, tmp_path):
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(0, 1, 5000), rng.uniform(0, 1, 5000), rng.normal(0, 0.002, 5000)]
    plane = PointCloud(xyz=xyz, rgb=np.full((5000, 3), 120), intensity=np.full(5000, 0.5))
    scan = write_cloud(plane, tmp_path / "plane.ply")
    out = tmp_path / "out"
    args = ["--threshold", "0.999", "--set", "detect.seed_threshold=0"]
    assert _detect(scan, out, trained / "model.safetensors", *args) == 0
    assert json.loads((out / "plane.cracks.json").read_text()) == []
    rows = list(csv.reader(open(out / "plane.cracks.csv")))
    assert len(rows) == 1  # header only


def test_bad_model_file_is_a_clear_error(scan, tmp_path, capsys):
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"not a model at all")
    assert _detect(scan, tmp_path / "o", bad) == 1
    err = capsys.readouterr().err
    assert "model.safetensors" in err and "Traceback" not in err
    assert _detect(scan, tmp_path / "o", tmp_path / "missing.safetensors") == 1


def test_detect_checks_its_detection_values_before_starting(scan, trained, tmp_path, capsys):
    model = trained / "model.safetensors"
    for flag, value, name in (
        ("--set", "detect.split_angle=100", "split_angle"),
        ("--threshold", "1.5", "threshold"),
        ("--radius", "0", "radius"),
        ("--min-points", "0", "min_points"),
    ):
        out = tmp_path / name
        assert _detect(scan, out, model, flag, value) == 1
        err = capsys.readouterr().err
        assert name in err and "Traceback" not in err
        assert not out.exists()  # no network time spent, no file written


def test_detect_checks_every_scan_before_starting(scan, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["detect", str(scan), str(tmp_path / "missing.ply"), "-o", str(out)]) == 1
    assert "missing.ply: no such file" in capsys.readouterr().err
    assert not (out / "scan.cracks.ply").exists()


def test_train_killed_at_any_moment_resumes_or_starts_over(scan, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    argv = [sys.executable, "-m", "pointcrack3d", "train", str(scan), "--epochs", "3"]
    argv += ["--no-progress", *_set_args(SMALL)]
    for delay in (1.5, 3.0, 4.5, 6.0):
        run = tmp_path / f"run-{delay}"
        child = subprocess.Popen([*argv, "-o", str(run)], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)  # fmt: skip
        time.sleep(delay)
        child.send_signal(signal.SIGKILL)
        child.wait()
        again = [*argv, "-o", str(run)] + (["--resume"] if (run / "last.ckpt").exists() else [])
        done = subprocess.run(again, capture_output=True, text=True)
        assert done.returncode == 0, (delay, done.stderr)
        epochs = [r["epoch"] for r in csv.DictReader(open(run / "log.csv"))]
        assert epochs == ["1", "2", "3"], (delay, epochs)
        assert load_model(run / "model.safetensors").meta["epoch"] in (1, 2, 3)


@pytest.mark.gpu
def test_detection_on_cuda_gives_the_cpus_probabilities():
    from pointcrack3d.config import DetectConfig
    from pointcrack3d.detect import detect_cloud
    from pointcrack3d.synth import make_scene

    cloud = make_scene("tiny", seed=3).cloud
    cpu = detect_cloud(cloud, load_model(), DetectConfig(device="cpu"))
    gpu = detect_cloud(cloud, load_model(), DetectConfig(device="cuda"))  # 64 tiles a batch
    np.testing.assert_allclose(gpu.probs, cpu.probs, atol=1e-4)
    assert [c.id for c in gpu.cracks] == sorted(set(gpu.crack_ids[gpu.crack_ids > 0].tolist()))
