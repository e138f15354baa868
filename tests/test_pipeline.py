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
from pointcrack3d.config import Config, apply_overrides, load_config
from pointcrack3d.io import read_cloud, write_cloud
from pointcrack3d.model_file import load_model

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
    from pointcrack3d.synthetic import make_scene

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
    h, dp = bundle.meta["threshold"], bundle.meta["min_mean_prob"]
    ds, r, n = bundle.meta["seed_threshold"], bundle.meta["radius"], bundle.meta["min_points"]
    if cal["crack_f1"] > 0:
        assert abs(h - cal["tile_threshold"]) <= 0.08 + 1e-9 and (dp == 0 or h < dp <= h + 0.12)
        assert ds == 0 or h < ds <= h + 0.15 + 1e-9
        assert r in (0.04, 0.03, 0.02) and n in (20, 15, 10, 5)
    else:  # nothing found on validation: the tile threshold, the paper's Δ_r and Δ_n, no Δ_S
        assert (h, dp, ds, r, n) == (cal["tile_threshold"], 0.0, 0.0, 0.04, 20)


def test_calibrating_again_keeps_the_tile_threshold_as_centre(scan, trained):
    from pointcrack3d.train import calibrate_detection, validation_clouds

    bundle = load_model(trained / "model.safetensors")
    first = bundle.meta["calibration"]["tile_threshold"]
    bundle.meta["threshold"] = 0.9  # as a calibrated model may carry
    config = apply_overrides(Config(), SMALL)
    again = calibrate_detection(bundle, validation_clouds([read_cloud(scan)], config), config)
    assert again["calibration"]["tile_threshold"] == first
    assert abs(again["threshold"] - first) <= 0.08 + 1e-9


def test_calibrate_writes_a_copy_that_detect_uses(scan, trained, tmp_path, capsys):
    from pointcrack3d.synthetic import make_scene
    from pointcrack3d.train import calibrate_detection, crack_instances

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
    want = calibrate_detection(original, [reference], config)
    keys = ("threshold", "radius", "min_points", "seed_threshold", "min_mean_prob", "stride")
    keys += ("split_angle", "core_step")
    for key in (*keys, "n_points"):
        assert got.meta[key] == want[key], key
    assert got.meta["calibrated_on"] == [str(held_out)]
    assert got.meta["calibration"]["val_cracks"] == len(np.unique(reference.instance)) - 1
    # detect takes Δ_H, Δ_r, Δ_S, Δ_p, the stride and the points per tile from it
    assert _detect(scan, tmp_path / "det", out) == 0
    used = load_config(tmp_path / "det" / "detect.config.yaml").detect
    assert (used.threshold, used.radius, used.stride) == (want["threshold"], want["radius"], 0.25)
    assert (used.n_points, used.min_points) == (384, want["min_points"])
    assert (used.split_angle, used.core_step) == (want["split_angle"], want["core_step"])
    # calibrating the calibrated model again keeps its tiling unless told otherwise
    again = tmp_path / "again.safetensors"
    argv_again = ["calibrate", str(held_out), "--model", str(out), "-o", str(again)]
    assert main(argv_again + _set_args(SMALL)) == 0
    assert "stride 0.25 m, 384 points per tile" in capsys.readouterr().out
    assert (load_model(again).meta["stride"], load_model(again).meta["n_points"]) == (0.25, 384)
    assert main(argv_again + ["--tile-points", "256", "--overwrite"] + _set_args(SMALL)) == 0
    assert (load_model(again).meta["stride"], load_model(again).meta["n_points"]) == (0.25, 256)
    # --min-points keeps Δ_n fixed instead of choosing it
    assert main(argv_again + ["--min-points", "7", "--overwrite"] + _set_args(SMALL)) == 0
    assert "Δ_n 7," in capsys.readouterr().out and load_model(again).meta["min_points"] == 7
    # --split-angle keeps the trace splitting fixed (0: off) instead of choosing it
    assert main(argv_again + ["--split-angle", "0", "--overwrite"] + _set_args(SMALL)) == 0
    assert "no trace splitting" in capsys.readouterr().out
    assert load_model(again).meta["split_angle"] == 0.0
    assert "split_angles" in load_model(again).meta["calibration"]  # core steps still chosen
    # and with --core-step as well, nothing is left to choose
    argv_fixed = ["--split-angle", "0", "--core-step", "0", "--overwrite"]
    assert main(argv_again + argv_fixed + _set_args(SMALL)) == 0
    assert "no trace splitting, no core splitting" in capsys.readouterr().out
    assert load_model(again).meta["core_step"] == 0.0
    assert "split_angles" not in load_model(again).meta["calibration"]
    # the crack precision and point recall asked for are recorded
    argv_floors = ["--min-crack-precision", "0.6", "--min-point-recall", "0.9", "--overwrite"]
    assert main(argv_again + argv_floors + _set_args(SMALL)) == 0
    asked = load_model(again).meta["calibration"]
    assert (asked["min_crack_precision"], asked["min_point_recall"]) == (0.6, 0.9)
    # (the two-epoch network finds little on it): a floor not reached is said
    printed = capsys.readouterr().out
    assert asked["recall"] < 0.9 and "no choice reached the point recall asked for (0.9)" in printed
    # an existing output is not replaced without --overwrite; a scan without labels is an error
    assert main(argv) == 1
    assert "exists" in capsys.readouterr().err
    other.labels = None
    bare = write_cloud(other, tmp_path / "bare.ply")
    assert main(["calibrate", str(bare), "--model", str(source), "-o", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert "bare.ply" in err and "labels" in err and "Traceback" not in err


def test_calibrate_tries_a_point_refiner_and_detect_runs_it(scan, trained, tmp_path, capsys):
    from pointcrack3d.refine import refine_features
    from pointcrack3d.synthetic import make_scene
    from pointcrack3d.tiling import CloudFeatures

    held_out = [
        write_cloud(make_scene("tiny", seed=s).cloud, tmp_path / f"h{s}.ply") for s in (4, 5)
    ]
    source = trained / "model.safetensors"
    base = ["calibrate", *map(str, held_out), "--model", str(source)] + _set_args(SMALL)
    base_refine = base + ["--refine", "try"]
    out = tmp_path / "refined.safetensors"
    assert main(base_refine + ["-o", str(out)]) == 0
    printed = capsys.readouterr().out
    got = load_model(out)
    cal = got.meta["calibration"]
    # two labelled scans: a refiner was fitted and kept only if it found more cracks (or as
    # many at a higher crack precision) on them; the other choice's scores are recorded
    assert ("without_refiner" in cal) == (cal["refiner"] == "kept")
    assert ("with_refiner" in cal) == (cal["refiner"] == "not kept")
    assert (got.refiner is not None) == (cal["refiner"] == "kept")
    assert f"point refiner {cal['refiner']}" in printed
    # without --refine: no refiner tried
    plain = tmp_path / "plain.safetensors"
    assert main(base + ["-o", str(plain)]) == 0
    assert load_model(plain).refiner is None
    assert load_model(plain).meta["calibration"]["refiner"] == "off"

    # detect with a refiner: points below its floor keep the network's probability, the rest
    # get the refiner's; --no-refine gives the network's alone
    bundle = load_model(out)
    if bundle.refiner is None:  # the refiner lost on these scans: fit one to test detection
        from pointcrack3d.refine import fit_refiner

        gen = np.random.default_rng(0)
        n_inputs = 3 + 2 * CloudFeatures(read_cloud(scan), bundle.features).n_columns
        bundle.refiner = fit_refiner(gen.normal(size=(60, n_inputs)), np.arange(60) % 2 == 0)
        from pointcrack3d.model_file import save_model

        save_model(bundle, out, overwrite=True)
    assert _detect(scan, tmp_path / "with", out) == 0
    assert _detect(scan, tmp_path / "without", out, "--no-refine") == 0
    with_r = read_cloud(tmp_path / "with" / "scan.cracks.ply").fields["crack_prob"]
    net = read_cloud(tmp_path / "without" / "scan.cracks.ply").fields["crack_prob"]
    floor = bundle.refiner.floor
    low = net < floor
    np.testing.assert_array_equal(with_r[low], net[low])
    cloud = read_cloud(scan)
    index = np.flatnonzero(~low)
    feats = CloudFeatures(cloud, bundle.features, bundle.tile.descriptor_spacing)
    rows = refine_features(cloud.xyz, net, feats, index, bundle.refiner.k)
    refined = bundle.refiner.combine(net[index], bundle.refiner.predict(rows))
    np.testing.assert_allclose(with_r[index], refined, atol=1e-6)
    # the refiner is not given descriptors at another spacing than it was fitted on
    assert _detect(scan, tmp_path / "other", out, "--descriptor-spacing", "0.01") == 1
    err = capsys.readouterr().err
    assert "point refiner" in err and "--no-refine" in err and "Traceback" not in err
    args = ["--descriptor-spacing", "0.01", "--no-refine"]
    assert _detect(scan, tmp_path / "other", out, *args) == 0


def test_detection_values_of_a_model_without_its_own_are_the_papers(trained):
    from pointcrack3d.config import DetectConfig
    from pointcrack3d.predict import resolve_detect_config

    bundle = load_model(trained / "model.safetensors")
    for key in ("threshold", "radius", "min_points", "min_mean_prob", "seed_threshold"):
        del bundle.meta[key]
    bundle.meta.pop("split_angle", None)  # model files from before trace splitting
    bundle.meta.pop("core_step", None)  # and before core splitting
    got = resolve_detect_config(DetectConfig(), bundle)
    assert (got.threshold, got.radius, got.min_points) == (0.59, 0.04, 20)
    assert (got.min_mean_prob, got.seed_threshold, got.split_angle) == (0.0, 0.0, 0.0)
    assert got.core_step == 0.0
    # given values win over the model's and the paper's
    bundle.meta["min_points"] = 15
    assert resolve_detect_config(DetectConfig(), bundle).min_points == 15
    assert resolve_detect_config(DetectConfig(min_points=5), bundle).min_points == 5


def test_descriptor_spacing_at_detection_and_calibration(scan, trained, tmp_path, capsys):
    from dataclasses import replace

    from pointcrack3d.config import DetectConfig
    from pointcrack3d.errors import ConfigError
    from pointcrack3d.model_file import save_model
    from pointcrack3d.predict import resolve_detect_config, with_descriptor_spacing

    source = trained / "model.safetensors"
    bundle = load_model(source)
    assert bundle.tile.descriptor_spacing is None
    assert resolve_detect_config(DetectConfig(), bundle).descriptor_spacing == 0.0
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
    assert load_config(tmp_path / "a" / "detect.config.yaml").detect.descriptor_spacing == 0.02
    assert load_config(tmp_path / "b" / "detect.config.yaml").detect.descriptor_spacing == 0.02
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
    from pointcrack3d.errors import ConfigError
    from pointcrack3d.predict import predict_cloud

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
    resolved = load_config(out / "detect.config.yaml").detect
    assert resolved.threshold == 0.3
    meta = load_model(trained / "model.safetensors").meta
    assert (resolved.min_mean_prob, resolved.min_points) == (
        meta["min_mean_prob"],
        meta["min_points"],
    )
    assert (resolved.radius, resolved.seed_threshold) == (meta["radius"], meta["seed_threshold"])
    # --seed-threshold and --radius reach the clustering: the ids are cluster_cracks' own
    seeded = tmp_path / "seeded"
    args = ["--threshold", "0.3", "--seed-threshold", "0.6", "--radius", "0.03"]
    args += ["--split-angle", "30", "--core-step", "0.1"]
    assert _detect(scan, seeded, trained / "model.safetensors", *args) == 0
    used = load_config(seeded / "detect.config.yaml").detect
    assert (used.threshold, used.seed_threshold, used.radius) == (0.3, 0.6, 0.03)
    assert used.split_angle == 30.0 and resolved.split_angle == meta.get("split_angle", 0.0)
    assert used.core_step == 0.1 and resolved.core_step == meta.get("core_step", 0.0)
    got = read_cloud(seeded / "scan.cracks.ply").fields
    expect = cluster_cracks(
        cloud.xyz,
        got["crack_prob"],
        0.3,
        0.03,
        used.min_points,
        used.min_mean_prob,
        0.6,
        30.0,
        core_step=0.1,
    )
    np.testing.assert_array_equal(got["crack_id"], expect)
    # Δ_H = 0 makes every point a crack point; Δ_p = 1 then keeps no cluster, Δ_p = 0 all
    for dp, found in (("0", True), ("1.0", False)):
        args = ["--threshold", "0", "--min-mean-prob", dp]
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
    assert _detect(scan, out, trained / "model.safetensors", "--threshold", "1.0") == 0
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
        ("--core-step", "1.5", "core_step"),
        ("--split-angle", "100", "split_angle"),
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


def test_an_ensemble_averages_its_networks_and_calibrates_and_detects(
    scan, trained, tmp_path, capsys
):
    import copy
    from dataclasses import replace

    from pointcrack3d.model_file import save_model
    from pointcrack3d.predict import predict_cloud

    first = trained / "model.safetensors"
    bundle = load_model(first)
    other = copy.deepcopy(bundle.model)
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.05 * torch.randn_like(p, generator=torch.Generator().manual_seed(1)))
    second = save_model(replace(bundle, model=other), tmp_path / "second.safetensors")
    out = tmp_path / "ensemble.safetensors"
    assert main(["ensemble", str(first), str(second), "-o", str(out)]) == 0
    assert "ensemble of 2 networks" in capsys.readouterr().out
    got = load_model(out)
    assert len(got.networks) == 2 and got.meta["ensemble_of"] == [str(first), str(second)]
    for key, value in other.state_dict().items():
        assert torch.equal(got.members[0].state_dict()[key], value), key
    cloud = read_cloud(scan)
    one, two = (predict_cloud(cloud, load_model(p)) for p in (first, second))
    np.testing.assert_allclose(predict_cloud(cloud, got), (one + two) / 2, atol=1e-6)
    # an ensemble joins an ensemble's networks; calibrating and detecting keep them all
    three = tmp_path / "three.safetensors"
    assert main(["ensemble", str(out), str(first), "-o", str(three)]) == 0
    assert len(load_model(three).networks) == 3
    calibrated = tmp_path / "calibrated.safetensors"
    argv = ["calibrate", str(scan), "--model", str(out), "-o", str(calibrated)]
    assert main(argv + _set_args(SMALL)) == 0
    assert len(load_model(calibrated).networks) == 2
    assert _detect(scan, tmp_path / "det", calibrated) == 0
    probs = read_cloud(tmp_path / "det" / "scan.cracks.ply").fields["crack_prob"]
    np.testing.assert_allclose(probs, (one + two) / 2, atol=1e-6)
    capsys.readouterr()
    # networks that take another input, one network alone, an existing output, fine-tuning
    odd = replace(
        bundle, normalizer={**bundle.normalizer, "low": [-1.0] * len(bundle.normalizer["low"])}
    )
    odd_path = save_model(odd, tmp_path / "odd.safetensors")
    assert main(["ensemble", str(first), str(odd_path), "-o", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "odd.safetensors" in err and "feature normalisation" in err and "Traceback" not in err
    assert main(["ensemble", str(first), "-o", str(tmp_path / "x")]) == 1
    assert "two or more networks" in capsys.readouterr().err
    assert main(["ensemble", str(first), str(second), "-o", str(out)]) == 1
    assert "exists" in capsys.readouterr().err
    argv = ["train", str(scan), "-o", str(tmp_path / "ft"), "--init", str(out), "--epochs", "1"]
    assert main(argv + ["--no-progress"]) == 1
    assert "an ensemble of 2 networks" in capsys.readouterr().err
