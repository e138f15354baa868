"""The point refiner: its features, fitting, cross-fitting, model file and detection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointcrack3d.refine import (
    PointRefiner,
    candidates,
    cross_fitted,
    fit_refiner,
    refine_features,
    refine_probs,
)


class Columns:
    """Features given as a plain (N, C) array, as CloudFeatures gives them."""

    def __init__(self, values):
        self.values = np.asarray(values, dtype=np.float32)
        self.n_columns = self.values.shape[1]

    def take(self, index):
        return self.values[np.asarray(index, dtype=np.int64)]


def _logit(p):
    return float(np.log(p / (1 - p)))


def test_features_of_a_hand_made_line():
    # Four points on a line 1 m apart: with k = 2 each point's neighbours are itself and the
    # nearer of the others (point 1's: 0 and 1, as 0 and 2 tie and the first is kept or not;
    # points 0 and 3 are unambiguous).
    xyz = np.array([[0.0, 0, 0], [1, 0, 0], [2.5, 0, 0], [4, 0, 0]])
    probs = np.array([0.5, 0.8, 0.2, 0.6])
    feats = Columns([[1.0], [3.0], [7.0], [5.0]])
    rows = refine_features(xyz, probs, feats, np.array([0, 3]), k=2)
    assert rows.shape == (2, 5)
    # point 0: neighbours 0, 1
    np.testing.assert_allclose(
        rows[0],
        [_logit(0.5), (_logit(0.5) + _logit(0.8)) / 2, _logit(0.8), 1.0, 1.0 - 2.0],
        rtol=1e-5,
    )
    # point 3: neighbours 3, 2
    np.testing.assert_allclose(
        rows[1],
        [_logit(0.6), (_logit(0.6) + _logit(0.2)) / 2, _logit(0.6), 5.0, 5.0 - 6.0],
        rtol=1e-5,
    )
    # without input features only the three probability columns
    assert refine_features(xyz, probs, None, np.array([1]), k=2).shape == (1, 3)


def test_features_do_not_depend_on_the_chunk(monkeypatch):
    import pointcrack3d.refine as refine

    gen = np.random.default_rng(0)
    xyz = gen.random((500, 3))
    probs = gen.random(500)
    feats = Columns(gen.random((500, 4)))
    index = np.flatnonzero(probs > 0.3)
    whole = refine_features(xyz, probs, feats, index, k=8)
    monkeypatch.setattr(refine, "_CHUNK", 7)
    np.testing.assert_array_equal(refine_features(xyz, probs, feats, index, k=8), whole)


def test_features_do_not_depend_on_the_order_of_the_points():
    gen = np.random.default_rng(6)
    xyz = gen.random((800, 3)) * [2.0, 2.0, 0.1]
    probs = gen.random(800)
    values = gen.random((800, 3))
    index = np.flatnonzero(probs > 0.5)
    whole = refine_features(xyz, probs, Columns(values), index, k=8)
    perm = gen.permutation(800)
    back = np.argsort(perm)  # point i of the original is point back[i] of the permuted cloud
    moved = refine_features(xyz[perm], probs[perm], Columns(values[perm]), back[index], k=8)
    np.testing.assert_allclose(moved, whole, rtol=1e-6, atol=1e-6)


def test_fit_learns_a_separable_rule_and_is_repeatable():
    gen = np.random.default_rng(1)
    x = gen.normal(size=(4000, 5)) * [1, 1, 1, 50, 1] + [0, 0, 0, 100, 0]
    y = x[:, 3] > 100  # a column far from zero and unit scale: the standardisation matters
    refiner = fit_refiner(x, y, epochs=20, seed=3)
    test = gen.normal(size=(1000, 5)) * [1, 1, 1, 50, 1] + [0, 0, 0, 100, 0]
    accuracy = np.mean((refiner.predict(test) >= 0.5) == (test[:, 3] > 100))
    assert accuracy > 0.97
    again = fit_refiner(x, y, epochs=20, seed=3)
    for key, value in refiner.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key


def test_refine_probs_scores_again_only_from_the_floor():
    gen = np.random.default_rng(2)
    xyz = gen.random((300, 3))
    probs = gen.random(300).astype(np.float32)
    feats = Columns(gen.random((300, 2)))
    refiner = PointRefiner(3 + 2 * 2, floor=0.6, k=4)
    out = refine_probs(xyz, probs, feats, refiner)
    low = probs < 0.6
    np.testing.assert_array_equal(out[low], probs[low])
    index = candidates(probs, 0.6)
    scores = refiner.predict(refine_features(xyz, probs, feats, index, 4))
    np.testing.assert_allclose(out[index], 0.5 * probs[index] + 0.5 * scores, rtol=1e-6)


def test_combine_weighs_the_network_by_network_weight():
    probs = np.array([0.4, 0.8, 1.0])
    scores = np.array([0.0, 0.2, 1.0])
    np.testing.assert_allclose(PointRefiner(3).combine(probs, scores), [0.2, 0.5, 1.0])
    np.testing.assert_allclose(
        PointRefiner(3, network_weight=0.25).combine(probs, scores), [0.1, 0.35, 1.0]
    )
    np.testing.assert_allclose(PointRefiner(3, network_weight=0).combine(probs, scores), scores)
    with pytest.raises(ValueError, match="network_weight"):
        PointRefiner(3, network_weight=1.5)


def test_a_refiner_saved_without_network_weight_stands_alone():
    hparams = PointRefiner(5).hparams
    assert hparams["network_weight"] == 0.5
    old = {k: v for k, v in hparams.items() if k != "network_weight"}
    assert PointRefiner.from_hparams(old).network_weight == 0.0


def test_cross_fitting_scores_each_scan_by_a_refiner_fitted_without_it():
    gen = np.random.default_rng(4)
    rows = [gen.normal(size=(200, 3)).astype(np.float32) for _ in range(3)]
    truth = [r[:, 0] > 0 for r in rows]
    final, scores = cross_fitted(rows, truth, seed=5)
    # halves: scans 0 and 2, scan 1
    on_odd = fit_refiner(rows[1], truth[1], seed=5)
    on_even = fit_refiner(np.concatenate([rows[0], rows[2]]), np.concatenate(truth[::2]), seed=5)
    np.testing.assert_array_equal(scores[0], on_odd.predict(rows[0]))
    np.testing.assert_array_equal(scores[2], on_odd.predict(rows[2]))
    np.testing.assert_array_equal(scores[1], on_even.predict(rows[1]))
    whole = fit_refiner(np.concatenate(rows), np.concatenate(truth), seed=5)
    np.testing.assert_array_equal(final.predict(rows[0]), whole.predict(rows[0]))
    # one scan, or a half with no crack point: nothing to cross-fit
    assert cross_fitted(rows[:1], truth[:1]) is None
    assert cross_fitted(rows[:2], [truth[0], np.zeros(200, bool)]) is None


def test_model_file_round_trip_with_and_without_a_refiner(tmp_path):
    from pointcrack3d.config import ModelConfig, TileConfig
    from pointcrack3d.errors import ModelFileError
    from pointcrack3d.model import PointConvSegNet
    from pointcrack3d.model_file import ModelBundle, load_model, save_model

    torch.manual_seed(0)
    net = PointConvSegNet(0, ModelConfig(features=(), width=0.125, n_centroids=(16, 8, 4, 2)))
    refiner = fit_refiner(np.random.default_rng(0).normal(size=(50, 3)), np.arange(50) % 2 == 0)
    tile = TileConfig(n_points=64)
    bundle = ModelBundle(model=net, features=(), normalizer={}, tile=tile, refiner=refiner)
    got = load_model(save_model(bundle, tmp_path / "with.safetensors"))
    assert got.refiner.hparams == refiner.hparams
    for key, value in refiner.state_dict().items():
        assert torch.equal(got.refiner.state_dict()[key], value), key
    plain = ModelBundle(model=net, features=(), normalizer={}, tile=tile)
    assert load_model(save_model(plain, tmp_path / "plain.safetensors")).refiner is None

    # refiner tensors whose shapes the header does not describe: a clear error
    from safetensors.torch import load_file, save_file

    from pointcrack3d.model_file import read_header

    header = read_header(tmp_path / "with.safetensors")
    header["refiner"]["hidden"] = [8, 8]
    import json

    state = load_file(str(tmp_path / "with.safetensors"))
    save_file(
        state, str(tmp_path / "bad.safetensors"), metadata={"pointcrack3d": json.dumps(header)}
    )
    with pytest.raises(ModelFileError, match="bad.safetensors"):
        load_model(tmp_path / "bad.safetensors")
    # a refiner that does not take what the model's features give: a clear error, not a
    # failure at detection
    wrong = fit_refiner(np.random.default_rng(0).normal(size=(50, 4)), np.arange(50) % 2 == 0)
    odd = ModelBundle(model=net, features=(), normalizer={}, tile=tile, refiner=wrong)
    save_model(odd, tmp_path / "odd.safetensors")
    with pytest.raises(ModelFileError, match="4 inputs") as caught:
        load_model(tmp_path / "odd.safetensors")
    assert str(caught.value).count("odd.safetensors") == 1


def _line_scan(seed: int):
    """A 0.6 m square of surface 1 cm apart with a crack line across it (instance 1), and
    probabilities: 0.8 on the crack, 0.45 beside it (within 2 cm), 0.1 elsewhere."""
    from pointcrack3d.cloud import PointCloud

    gen = np.random.default_rng(seed)
    g = np.arange(0, 0.6, 0.01)
    surface = np.column_stack([np.repeat(g, g.size), np.tile(g, g.size), np.zeros(g.size**2)])
    crack = np.column_stack(
        [np.arange(0.05, 0.55, 0.004), np.full(125, 0.305), np.full(125, -0.01)]
    )
    xyz = np.concatenate([surface, crack]) + gen.normal(0, 1e-4, (surface.shape[0] + 125, 3))
    instance = np.r_[np.zeros(surface.shape[0], np.int32), np.ones(125, np.int32)]
    near = np.abs(xyz[:, 1] - 0.305) <= 0.02
    probs = np.where(instance > 0, 0.8, np.where(near, 0.45, 0.1)) + gen.normal(
        0, 0.01, xyz.shape[0]
    )
    cloud = PointCloud(xyz=xyz, labels=(instance > 0).astype(np.int32), instance=instance)
    return cloud, np.clip(probs, 0, 1).astype(np.float32)


def test_refined_choice_on_hand_made_scans():
    from types import SimpleNamespace

    from pointcrack3d.config import Config
    from pointcrack3d.train import _refined_choice

    scans = [_line_scan(s) for s in (0, 1, 2)]
    bundle = SimpleNamespace(features=(), tile=SimpleNamespace(descriptor_spacing=None))
    clouds, probs = [c for c, _ in scans], [p for _, p in scans]
    got = _refined_choice(bundle, clouds, probs, (0.04,), (5,), Config())
    assert isinstance(got["refiner"], PointRefiner) and got["refiner"].floor == 0.4
    # the crack line is the one crack of each scan and the refiner keeps it
    assert got["chosen"]["scores"]["cr_det"] == 1.0
    assert got["chosen"]["threshold"] >= 0.4
    # one scan: nothing to cross-fit
    assert _refined_choice(bundle, clouds[:1], probs[:1], (0.04,), (5,), Config()) is None


@pytest.mark.parametrize(("better", "mode"), [(True, "try"), (False, "try"), (False, "keep")])
def test_calibration_keeps_the_refiner_only_when_it_finds_more(monkeypatch, better, mode):
    from types import SimpleNamespace

    import pointcrack3d.predict as predict
    import pointcrack3d.train as train
    from pointcrack3d.config import Config, apply_overrides
    from pointcrack3d.errors import ConfigError

    scans = [_line_scan(s) for s in (0, 1)]
    probs = {id(c): p for c, p in scans}
    probs_list = [p for _, p in scans]
    monkeypatch.setattr(predict, "predict_cloud", lambda cloud, *a, **k: probs[id(cloud)])
    plain = train.choose_detection_parameters(
        [c for c, _ in scans],
        [p for _, p in scans],
        0.5,
        train.CALIBRATION_RADII,
        train.CALIBRATION_MIN_POINTS,
    )["scores"]
    step = 0.01 if better else -0.01
    other = {
        "threshold": 0.77,
        "radius": 0.02,
        "min_points": 5,
        "seed_threshold": 0.0,
        "min_mean_prob": 0.0,
        "scores": {**plain, "cr_pre": plain["cr_pre"] + step},
    }
    sentinel = object()
    monkeypatch.setattr(
        train,
        "_refined_choice",
        lambda *a, **k: {"refiner": sentinel, "chosen": dict(other), "probs": probs_list},
    )
    bundle = SimpleNamespace(meta={"threshold": 0.5})
    config = apply_overrides(Config(), [f"train.refine={mode}"])
    got = train.calibrate_detection(bundle, [c for c, _ in scans], config)
    if better or mode == "keep":  # as many cracks more precisely, or told to keep it
        assert got["refiner"] is sentinel and got["threshold"] == 0.77
        assert got["calibration"]["refiner"] == "kept"
        assert got["calibration"]["without_refiner"]["cr_pre"] == plain["cr_pre"]
    else:
        assert "refiner" not in got and got["threshold"] != 0.77
        assert got["calibration"]["refiner"] == "not kept"
        assert got["calibration"]["with_refiner"]["cr_pre"] == plain["cr_pre"] - 0.01
    off = train.calibrate_detection(bundle, [c for c, _ in scans], Config())
    assert "refiner" not in off and off["calibration"]["refiner"] == "off"
    with pytest.raises(ConfigError, match="train.refine"):
        train.calibrate_detection(
            bundle, [c for c, _ in scans], apply_overrides(Config(), ["train.refine=always"])
        )
    # YAML's unquoted off reads as false: the same as "off"
    unquoted = train.calibrate_detection(
        bundle, [c for c, _ in scans], apply_overrides(Config(), ["train.refine=off"])
    )
    assert unquoted["calibration"]["refiner"] == "off"
