"""The gradient-boosting baseline: its trees, its features, its model file and its commands."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.baselines import TreeEnsemble, point_feature_names, point_features


def _fitted(seed=0, n=3000):
    from sklearn.ensemble import HistGradientBoostingClassifier

    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 5))
    x[rng.random(x.shape) < 0.05] = np.nan  # missing values take the learnt side
    y = (np.nan_to_num(x[:, 0]) + 0.5 * np.nan_to_num(x[:, 1]) ** 2 > 0.7) ^ (rng.random(n) < 0.1)
    est = HistGradientBoostingClassifier(max_iter=40, random_state=seed).fit(x, y)
    return est, x


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trees_reproduce_scikit_learn(seed):
    est, x = _fitted(seed)
    model = TreeEnsemble.from_sklearn(est, ["rgb"])
    np.testing.assert_allclose(model.predict_proba(x), est.predict_proba(x)[:, 1], atol=1e-9)


def test_trees_by_hand():
    # one stump: x0 <= 1 -> -2, else +3 (NaN goes right); base 0.5
    model = TreeEnsemble(3, 1, 1, ["intensity"], base=0.5)
    for name, values in {"feature": [0, 0, 0], "left": [1, -1, -1], "right": [2, -1, -1],
                         "missing_left": [0, 0, 0], "threshold": [1.0, 0, 0],
                         "value": [0.0, -2.0, 3.0], "roots": [0]}.items():  # fmt: skip
        getattr(model, name).copy_(__import__("torch").tensor(values))
    got = model.predict_proba(np.array([[0.0], [1.0], [1.5], [np.nan]]))
    want = 1 / (1 + np.exp(-np.array([-1.5, -1.5, 3.5, 3.5])))
    np.testing.assert_allclose(got, want)
    with pytest.raises(Exception, match="trees need 1"):
        model.predict_proba(np.zeros((2, 3)))


def test_point_features_columns_and_units(tiny_cloud):
    feats = point_features(tiny_cloud, ("rgb", "intensity", "local"))
    names = point_feature_names(("rgb", "intensity", "local"))
    assert feats.shape == (len(tiny_cloud), len(names)) and len(names) == 4 * 3 + 7
    assert names[4] == "red_contrast_16" and names[-1] == "density"
    units = tiny_cloud.subset(slice(None))
    units.intensity = tiny_cloud.intensity * 2000 + 1600  # a scanner's own units
    np.testing.assert_allclose(point_features(units, ("rgb", "intensity", "local")), feats,
                               atol=1e-5)  # fmt: skip


def test_gbm_model_file_round_trip_and_detect(tmp_path):
    from pointcrack3d.baselines import fit_gbm
    from pointcrack3d.config import Config
    from pointcrack3d.detect import detect_cloud
    from pointcrack3d.model.file import ModelBundle, load_model, save_model
    from pointcrack3d.synth import make_scene

    cloud = make_scene("tiny", seed=2).cloud
    config = Config()
    model = fit_gbm([cloud], config)
    bundle = ModelBundle(model, config.model.features, {}, config.tile)
    back = load_model(save_model(bundle, tmp_path / "gbm.safetensors"))
    assert isinstance(back.model, TreeEnsemble)
    want = model.cloud_probs(cloud, None)
    found = detect_cloud(cloud, back)
    np.testing.assert_array_equal(found.probs, want)
    assert found.crack_ids.shape == (len(cloud),)


def test_train_gbm_and_crossval_commands(tmp_path, capsys):
    from pointcrack3d.cli import main
    from pointcrack3d.io import write_cloud
    from pointcrack3d.synth import make_scene

    scans = [str(write_cloud(make_scene("tiny", seed=s).cloud, tmp_path / f"s{s}.ply"))
             for s in (1, 2, 3)]  # fmt: skip
    assert main(["train", *scans[:2], "-o", str(tmp_path / "run"), "--kind", "gbm"]) == 0
    model = tmp_path / "run" / "model.safetensors"
    assert model.is_file() and (tmp_path / "run" / "config.yaml").is_file()
    out = tmp_path / "det"
    assert main(["detect", scans[2], "--model", str(model), "-o", str(out), "--no-progress"]) == 0
    assert (out / "s3.cracks.csv").is_file()
    cv = tmp_path / "cv"
    assert main(["crossval", *scans, "-o", str(cv), "--kind", "gbm", "--no-progress"]) == 0
    lines = (cv / "crossval.csv").read_text().splitlines()
    assert lines[0].startswith("fold,scan,kind,points,precision,recall,f1")
    assert len(lines) == 4 and all(",gbm," in line for line in lines[1:])
    assert sorted(p.name for p in cv.glob("fold-*")) == ["fold-1-s1", "fold-2-s2", "fold-3-s3"]
    # a second run reuses every finished fold
    before = (cv / "fold-2-s2" / "model.safetensors").stat().st_mtime_ns
    assert main(["crossval", *scans, "-o", str(cv), "--kind", "gbm", "--no-progress"]) == 0
    assert (cv / "fold-2-s2" / "model.safetensors").stat().st_mtime_ns == before
    assert (cv / "crossval.csv").read_text().splitlines() == lines
    capsys.readouterr()
    assert main(["crossval", scans[0], "-o", str(tmp_path / "one"), "--kind", "gbm"]) == 1
    assert "at least two" in capsys.readouterr().err
    # the folds of one run are never taken for another's
    for other in (["--kind", "mpfh"], ["--kind", "gbm", "--set", "train.seed=3"]):
        assert main(["crossval", *scans, "-o", str(cv), *other, "--no-progress"]) == 1
        assert "another cross-validation" in capsys.readouterr().err
    assert main(["crossval", *scans[:2], "-o", str(cv), "--kind", "gbm"]) == 1
    assert main(["crossval", *scans, "-o", str(tmp_path / "x"), "--kind", "gbm",
                 "--init", str(model)]) == 1  # fmt: skip
    assert "--init applies to --kind network only" in capsys.readouterr().err


def test_mpfh_baseline_trains_saves_and_detects(tmp_path):
    from pointcrack3d.baselines import PointMLP, mpfh_features
    from pointcrack3d.cli import main
    from pointcrack3d.detect import detect_cloud
    from pointcrack3d.io import write_cloud
    from pointcrack3d.model.file import load_model
    from pointcrack3d.synth import make_scene

    scan = write_cloud(make_scene("tiny", seed=4).cloud, tmp_path / "s.ply")
    assert main(["train", str(scan), "-o", str(tmp_path / "run"), "--kind", "mpfh"]) == 0
    bundle = load_model(tmp_path / "run" / "model.safetensors")
    assert isinstance(bundle.model, PointMLP) and bundle.detection is not None
    cloud = make_scene("tiny", seed=5).cloud
    assert mpfh_features(cloud).shape == (len(cloud), 36)
    found = detect_cloud(cloud, bundle)
    np.testing.assert_array_equal(found.probs, bundle.model.cloud_probs(cloud, None))
    assert 0 <= found.probs.min() and found.probs.max() <= 1


def test_baseline_training_features_are_the_whole_scans(tiny_cloud):
    from pointcrack3d.baselines.gbm import training_rows

    cloud = tiny_cloud.subset(slice(None))
    cloud.labels = (np.arange(len(cloud)) % 3 == 0).astype(np.int32)
    rows = [np.arange(0, len(cloud), 2)]
    x, y = training_rows([cloud], rows, 0, lambda c: point_features(c, ("rgb", "intensity")), 10**6)
    whole = point_features(cloud, ("rgb", "intensity"))
    np.testing.assert_array_equal(x, whole[rows[0]])  # as detection sees those points
    np.testing.assert_array_equal(y, cloud.labels[rows[0]] > 0)


def test_init_with_a_baseline_and_mpfh_without_colour_are_refused(tmp_path, capsys):
    from pointcrack3d.baselines import mpfh_features
    from pointcrack3d.cli import main
    from pointcrack3d.errors import BadInputError
    from pointcrack3d.io import write_cloud
    from pointcrack3d.synth import make_scene

    cloud = make_scene("tiny", seed=1).cloud
    scan = write_cloud(cloud, tmp_path / "s.ply")
    assert main(["train", str(scan), "-o", str(tmp_path / "gbm"), "--kind", "gbm"]) == 0
    capsys.readouterr()
    base = str(tmp_path / "gbm" / "model.safetensors")
    assert main(["train", str(scan), "-o", str(tmp_path / "net"), "--init", base]) == 1
    err = capsys.readouterr().err
    assert "--init needs a network's model file" in err and "Traceback" not in err
    cloud.rgb = None
    with pytest.raises(BadInputError, match="MPFH baseline needs colour"):
        mpfh_features(cloud)


def test_evaluate_takes_the_table_of_its_own_run(tmp_path):
    from pointcrack3d.evaluate import _detected_table
    from pointcrack3d.io import read_cloud, write_cloud
    from pointcrack3d.measure import write_crack_table
    from pointcrack3d.synth import make_scene

    cloud = make_scene("tiny", seed=1).cloud
    ids = np.zeros(len(cloud), np.int32)
    ids[:10] = 1
    path = write_cloud(cloud.with_fields(crack_id=ids, crack_prob=np.zeros(len(cloud))),
                       tmp_path / "a.cracks.cracks.ply")  # fmt: skip
    from pointcrack3d.measure import CrackMeasure

    def row(width):
        return CrackMeasure(1, 10, 0.0, 0.0, 0.0, 1.0, 1.0, 0, width, width, 0.0, 0.0, 0.5)

    write_crack_table([row(0.1)], tmp_path / "a.cracks.csv", tmp_path / "a.cracks.json")
    write_crack_table([row(9.9)], tmp_path / "a.cracks.cracks.csv",
                      tmp_path / "a.cracks.cracks.json")  # fmt: skip
    got = _detected_table(read_cloud(path), ids)
    assert [r.width_max_m for r in got] == [9.9]


def test_a_gbm_file_of_other_feature_columns_is_refused(tmp_path):
    """Trees index columns by position: a file fitted on another column order is refused."""
    from pointcrack3d.config import TileConfig
    from pointcrack3d.errors import ModelFileError
    from pointcrack3d.model.file import ModelBundle, load_model, save_model

    model = TreeEnsemble(1, 1, 4, ("rgb", "intensity"))
    assert model.hparams["columns"][4:6] == ["red_contrast_16", "green_contrast_16"]
    normalizer = {"kind": "minmax", "low": [0.0] * 4, "high": [1.0] * 4}
    bundle = ModelBundle(model, ("rgb", "intensity"), normalizer, TileConfig())
    save_model(bundle, tmp_path / "ok.safetensors")
    assert load_model(tmp_path / "ok.safetensors").model.hparams == model.hparams
    model.hparams["columns"] = model.hparams["columns"][::-1]
    save_model(bundle, tmp_path / "other.safetensors")
    with pytest.raises(ModelFileError, match="other.safetensors.*train the model again"):
        load_model(tmp_path / "other.safetensors")
    # files written before the columns were recorded: read where their order is this one's
    # (one channel set), refused where it is not (colour and intensity: old order r g b i,
    # then r16 g16 b16 i16)
    del model.hparams["columns"]
    save_model(bundle, tmp_path / "old.safetensors")
    with pytest.raises(ModelFileError, match="intensity_contrast_16', 'red_contrast_64"):
        load_model(tmp_path / "old.safetensors")
    alone = TreeEnsemble(1, 1, 3, ("intensity",))
    del alone.hparams["columns"]
    one = ModelBundle(alone, ("intensity",), {"kind": "minmax", "low": [0.0], "high": [1.0]},
                      TileConfig())  # fmt: skip
    save_model(one, tmp_path / "alone.safetensors")
    assert load_model(tmp_path / "alone.safetensors").model.hparams["columns"] == [
        "intensity", "intensity_contrast_16", "intensity_contrast_64"
    ]  # fmt: skip
