"""Training-set assembly (paper §IV-A) and the model file."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config, apply_overrides
from pointcrack3d.dataset import (
    build_tiles,
    crack_instances,
    crack_weights,
    prepare_data,
    split_training_points,
)
from pointcrack3d.errors import BadInputError, ConfigError, ModelFileError
from pointcrack3d.train import _loss


def _strips(n_cracks: int = 6, seed: int = 0) -> PointCloud:
    """A 3 m x 1 m plane at 1 cm spacing with straight 2 cm-wide cracks every 0.5 m."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(0, 3, 0.01), np.arange(0, 1, 0.01), indexing="ij")
    xyz = np.c_[u.ravel(), v.ravel(), rng.normal(0, 1e-3, u.size)]
    instance = np.zeros(u.size, np.int32)
    for k in range(n_cracks):
        instance[np.abs(xyz[:, 0] - (0.25 + 0.5 * k)) < 0.01] = k + 1
    return PointCloud(xyz=xyz, labels=(instance > 0).astype(np.int32), instance=instance)


def test_split_keeps_cracks_whole_and_apart():
    cloud = _strips()
    config = apply_overrides(Config(), ["train.edge_distance=0.05", "train.negatives=0"])
    train, val = split_training_points(cloud, config, np.random.default_rng(1))
    assert np.intersect1d(train, val).size == 0
    train_ids = set(np.unique(cloud.instance[train])) - {0}
    val_ids = set(np.unique(cloud.instance[val])) - {0}
    assert train_ids.isdisjoint(val_ids) and len(val_ids) == 2 and len(train_ids) == 4
    for cid in train_ids:  # every point of a training crack is in the training set
        assert np.isin(np.flatnonzero(cloud.instance == cid), train).all()
    # surface kept only within edge_distance of a crack (cracks 2 cm wide, centres on a grid)
    surface = train[cloud.instance[train] == 0]
    centres = 0.25 + 0.5 * np.arange(6)
    dist = np.abs(cloud.xyz[surface, 0][:, None] - centres[None]).min(axis=1)
    assert dist.max() <= 0.01 + 0.05 + 1e-9


def test_negatives_add_whole_blocks_of_surface():
    cloud = _strips()
    config = apply_overrides(Config(), ["train.edge_distance=0.05", "train.negatives=1.0"])
    train, val = split_training_points(cloud, config, np.random.default_rng(1))
    assert np.union1d(train, val).size == len(cloud) and np.intersect1d(train, val).size == 0
    # validation holds surface away from its cracks too, in whole blocks of one tile side
    val_ids = np.unique(cloud.instance[val])
    centres = 0.25 + 0.5 * (val_ids[val_ids > 0] - 1)
    far = val[np.abs(cloud.xyz[val, 0][:, None] - centres[None]).min(axis=1) > 0.06]
    assert far.size > 0
    block = np.floor((cloud.xyz - cloud.xyz.min(axis=0)) / config.tile.size).astype(int)
    rest = np.setdiff1d(np.arange(len(cloud)), np.flatnonzero(cloud.instance > 0))
    rest = rest[np.abs(cloud.xyz[rest, 0][:, None] - (0.25 + 0.5 * np.arange(6))).min(1) > 0.06]
    in_val = np.isin(rest, val)
    for b in np.unique(block[rest], axis=0):
        here = np.all(block[rest] == b, axis=1)
        assert in_val[here].all() or not in_val[here].any()


def test_instances_from_labels_when_the_scan_has_none():
    cloud = _strips(3)
    bare = PointCloud(xyz=cloud.xyz, labels=cloud.labels)
    inst = crack_instances(bare)
    assert len(np.unique(inst[inst > 0])) == 3
    assert ((inst > 0) == (cloud.labels > 0)).all()
    with pytest.raises(BadInputError, match="labels"):
        crack_instances(PointCloud(xyz=cloud.xyz))


def test_crack_weights_on_a_hand_made_case():
    # cracks of 1, 4 and 16 points over two scans: median 4
    a = np.array([0, 1, 2, 2, 2, 2, 0], np.int32)
    b = np.array([3] * 16 + [0], np.int32)
    wa, wb = crack_weights([a, b], 0.5)  # cracks above the median weigh 1, not less
    np.testing.assert_allclose(wa, [1, 2, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(wb, [1] * 17)
    wa, wb = crack_weights([a, b], 2.0)  # 16 capped at the largest weight, 10
    np.testing.assert_allclose(wa, [1, 10, 1, 1, 1, 1, 1])
    c = np.array([1, 2, 2, 3, 3, 3, 3, 0], np.int32)  # sizes 1, 2, 4: median 2
    np.testing.assert_allclose(crack_weights([c], 1.0)[0], [2, 1, 1, 1, 1, 1, 1, 1])
    assert all((w == 1).all() for w in crack_weights([a, b], 0.0))
    assert (crack_weights([np.zeros(3, np.int32)], 1.0)[0] == 1).all()
    for bad in (-0.5, float("nan")):
        with pytest.raises(ConfigError, match="crack_balance"):
            crack_weights([a], bad)


def test_weighted_loss_is_the_mean_of_weighted_point_losses():
    import torch

    from pointcrack3d.losses import focal_loss

    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 50, generator=gen) * 3
    target = (torch.rand(2, 50, generator=gen) < 0.3).float()
    weight = torch.rand(2, 50, generator=gen) * 4
    for loss in ("focal", "bce"):
        config = apply_overrides(Config(), [f"train.loss={loss}"])
        per_point = (
            focal_loss(logits, target, gamma=4.0, alpha=0.75, reduction="none")
            if loss == "focal"
            else torch.nn.functional.binary_cross_entropy_with_logits(
                logits, target, reduction="none"
            )
        )
        ref = sum(float(per_point.view(-1)[i] * weight.view(-1)[i]) for i in range(100)) / 100
        assert float(_loss(logits, target, config, weight)) == pytest.approx(ref, rel=1e-5)
        assert float(_loss(logits, target, config, torch.ones_like(weight))) == pytest.approx(
            float(_loss(logits, target, config)), rel=1e-6
        )


def test_training_tiles_carry_the_weights_of_their_points():
    cloud = _strips(6)
    # crack 1 made a quarter as long as the others: fewer points, more weight
    narrow = (cloud.instance == 1) & (cloud.xyz[:, 1] > 0.25)
    cloud.instance[narrow] = 0
    cloud.labels[narrow] = 0
    base = ["train.edge_distance=0.05", "tile.n_points=256", "tile.min_points=64"]
    base += ["model.features=[]", "train.val_fraction=0", "train.crack_balance=0"]
    base += ["train.negatives=0"]
    plain = prepare_data([cloud], apply_overrides(Config(), base))[0]
    assert plain.weights is None
    config = apply_overrides(Config(), [*base, "train.crack_balance=1"])
    tiles = prepare_data([cloud], config)[0]
    assert tiles.weights.shape == tiles.labels.shape
    np.testing.assert_array_equal(tiles.labels, plain.labels)
    assert (tiles.weights[tiles.labels == 0] == 1).all()
    crack_w = np.unique(tiles.weights[tiles.labels > 0])
    assert crack_w.max() > 1 and crack_w.min() == 1
    # tile by tile, the weights are those of the sampled points
    w = crack_weights([cloud.instance], 1.0)[0]
    direct = build_tiles([cloud], config, None, copies=0, seed=3, point_weights=[w])
    sizes = {int(c): int((cloud.instance == c).sum()) for c in np.unique(cloud.instance) if c}
    median = float(np.median(list(sizes.values())))
    expect = np.array(sorted({float(np.clip(median / n, 1, 10)) for n in sizes.values()} | {1.0}))
    got = np.unique(direct.weights)
    assert np.abs(got[:, None] - expect[None]).min(axis=1).max() < 1e-6


def test_a_scan_without_cracks_cannot_train():
    cloud = _strips(0)
    with pytest.raises(BadInputError, match="no crack"):
        split_training_points(cloud, Config(), np.random.default_rng(0))


def test_model_file_round_trip_and_refusals(tmp_path):
    import torch

    from pointcrack3d.config import ModelConfig, TileConfig
    from pointcrack3d.model import PointConvSegNet
    from pointcrack3d.model.file import ModelBundle, load_model, save_model

    torch.manual_seed(0)
    cfg = ModelConfig(width=0.125, n_centroids=(64, 16, 8, 4))
    net = PointConvSegNet(4, cfg, pos_fraction=0.1).eval()
    tile = TileConfig(n_points=64, descriptor_spacing=0.004)
    bundle = ModelBundle(net, ("rgb", "intensity"), {"low": [0] * 4, "high": [1] * 4}, tile,
                         {"note": "test"})  # fmt: skip
    path = save_model(bundle, tmp_path / "m.safetensors")
    back = load_model(path)
    assert back.features == ("rgb", "intensity") and back.tile.n_points == 64
    assert back.tile.descriptor_spacing == 0.004
    assert back.meta["note"] == "test" and back.detection is None
    x, f = torch.rand(2, 64, 3), torch.rand(2, 64, 4)
    for name, tensor in net.state_dict().items():  # the weights come back bit for bit
        torch.testing.assert_close(back.model.state_dict()[name], tensor, rtol=0, atol=0)
    # the same weights give the same output (to rounding: kernels may differ run to run)
    torch.testing.assert_close(back.model(x, f), net(x, f), rtol=0, atol=1e-6)
    with pytest.raises(FileExistsError):
        save_model(bundle, path)
    data = path.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="cut.safetensors"):
        load_model(tmp_path / "cut.safetensors")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ModelFileError, match="not a PointCrack3D model"):
        load_model(tmp_path / "other.safetensors")


def test_model_file_carries_typed_detection_values(tmp_path):
    import json

    from safetensors.torch import load_file, save_file

    from pointcrack3d.config import DetectionParams, ModelConfig, TileConfig
    from pointcrack3d.model import PointConvSegNet
    from pointcrack3d.model.file import ModelBundle, load_model, read_header, save_model

    net = PointConvSegNet(0, ModelConfig(features=(), width=0.125, n_centroids=(64, 16, 8, 4)))
    params = DetectionParams(0.4, 0.03, 7, 0.45, 0.5, 30.0, n_points=128)
    bundle = ModelBundle(net, (), {}, TileConfig(n_points=64), detection=params)
    path = save_model(bundle, tmp_path / "d.safetensors")
    assert load_model(path).detection == params
    assert read_header(path)["detection"]["min_points"] == 7
    for key, value, words in (
        ("radius", "0.03", "radius: expected a number"),
        ("min_points", 7.5, "min_points: expected a whole number"),
        ("threshold", 1.5, "threshold must be in"),
        ("core_step", 0.1, "unknown detection value"),
    ):
        header = read_header(path)
        header["detection"][key] = value
        bad = tmp_path / f"bad_{key}.safetensors"
        save_file(load_file(str(path)), str(bad), metadata={"pointcrack3d": json.dumps(header)})
        with pytest.raises(ModelFileError, match=words) as err:
            load_model(bad)
        assert str(bad) in str(err.value) and "\n" not in str(err.value)


def _choose(clouds, probs, base, slack=0.05, **grid) -> dict:
    """choose_detection_parameters' values and scores as one mapping."""
    from dataclasses import asdict

    from pointcrack3d.calibrate import Grid, choose_detection_parameters

    params, scores = choose_detection_parameters(clouds, probs, base, Grid(**grid), slack)
    return {**asdict(params), "scores": scores, "params": params}


def _chosen(result: dict) -> tuple:
    return tuple(result[k] for k in ("threshold", "min_mean_prob"))


def _cloud(xyz: np.ndarray, instance) -> PointCloud:
    instance = np.asarray(instance, dtype=np.int32)
    return PointCloud(xyz=xyz, labels=(instance > 0).astype(np.int32), instance=instance)


LINE = np.column_stack([np.arange(30) * 0.01, np.zeros(30), np.zeros(30)])


def test_detection_parameters_chosen_for_the_crack_score():
    # Two cracks (30 points each, prob 0.6) and a false blob (30 points, prob 0.515), 1 m apart.
    xyz = np.vstack([LINE, LINE + [1, 0, 0], LINE + [2, 0, 0]])
    cloud = _cloud(xyz, np.repeat([1, 2, 0], 30))
    probs = np.repeat([0.6, 0.6, 0.515], 30)
    got = _choose([cloud], [probs], base=0.5)
    # Δ_H = 0.42 keeps the blob unless Δ_p > 0.515: the first (lowest) perfect choice, without
    # seeded growth (tried first) and at the one Δ_r given.
    assert _chosen(got) == (0.42, 0.52) and (got["seed_threshold"], got["radius"]) == (0, 0.04)
    assert got["scores"] == {
        "cr_det": 1.0, "cr_con": 1.0, "cr_pre": 1.0, "crack_score": 1.0, "recall": 1.0,
        "point_f1": 1.0, "best_threshold_f1": 1.0,
    }  # fmt: skip
    assert got["min_points"] == 20
    # A third, faint crack like the blob: keeping it (Δ_p off) finds all three cracks at crack
    # precision 3/4 (crack score 3 / (1 + 1 + 4/3) = 0.9); dropping both finds 2/3 at
    # precision 1 (0.857).
    cloud4 = _cloud(np.vstack([xyz, LINE + [3, 0, 0]]), np.repeat([1, 2, 0, 3], 30))
    probs4 = np.concatenate([probs, np.full(30, 0.515)])
    got = _choose([cloud4], [probs4], base=0.5)
    assert _chosen(got) == (0.42, 0.0) and got["scores"]["cr_pre"] == 0.75
    assert got["scores"]["crack_score"] == pytest.approx(0.9)
    assert got["scores"]["point_f1"] == pytest.approx(180 / 210)
    # Nothing found at any choice: the base threshold, the first Δ_r, no Δ_S or Δ_p.
    got = _choose([cloud], [np.zeros(90)], base=0.5, radii=(0.03, 0.02))
    assert _chosen(got) == (0.5, 0.0) and (got["seed_threshold"], got["radius"]) == (0, 0.03)
    assert got["scores"]["crack_score"] == 0.0


def test_detection_parameters_keep_the_point_f1_near_the_best_single_threshold():
    # Cracks A and B, 30 points each (0.6) on one line, 6 cm apart; five faint points of A
    # (0.45) fill the gap. From Δ_H 0.45 the one cluster holds every crack point (point F1 1,
    # the best single threshold's) but hits A alone; above it, the two cracks come apart at
    # point F1 120 / 125.
    xyz = np.vstack([LINE, LINE[:5] + [0.30, 0, 0], LINE + [0.36, 0, 0]])
    cloud = _cloud(xyz, np.repeat([1, 1, 2], [30, 5, 30]))
    probs = np.repeat([0.6, 0.45, 0.6], [30, 5, 30])
    got = _choose([cloud], [probs], 0.5, seed_steps=(0,))
    assert got["threshold"] == 0.46 and got["scores"]["cr_det"] == 1.0
    assert got["scores"]["point_f1"] == pytest.approx(120 / 125)
    assert got["scores"]["best_threshold_f1"] == 1.0
    # Within 0.01 of the best, only the one cluster is admissible.
    got = _choose([cloud], [probs], 0.5, slack=0.01, seed_steps=(0,))
    assert got["threshold"] == 0.42 and got["scores"]["cr_det"] == 0.5
    assert got["scores"]["point_f1"] == 1.0
    # Seeded growth has both: the strong points link each crack, the faint ones join A.
    got = _choose([cloud], [probs], 0.5, slack=0.01)
    assert (got["threshold"], got["seed_threshold"]) == (0.42, 0.47)
    assert got["scores"]["crack_score"] == 1.0 and got["scores"]["point_f1"] == 1.0


def test_detection_parameters_choose_the_crack_size():
    # Cracks of 30 and 12 points (prob 0.6) and a false blob of 16 points (0.6), 1 m apart.
    xyz = np.vstack([LINE, LINE[:12] + [1, 0, 0], LINE[:16] + [2, 0, 0]])
    cloud = _cloud(xyz, np.repeat([1, 2, 0], [30, 12, 16]))
    probs = np.full(58, 0.6)
    # Δ_n 20 finds only the first (crack score 0.75); 15 keeps the blob too (0.6); 10 finds
    # both cracks at precision 2/3 (0.857).
    got = _choose([cloud], [probs], 0.5, min_points=(20, 15, 10))
    assert got["min_points"] == 10 and got["scores"]["cr_det"] == 1.0
    assert got["scores"]["cr_pre"] == pytest.approx(2 / 3) and got["scores"]["recall"] == 1.0
    # One Δ_n given: that one, as a number or in a sequence.
    for n in (20, [20]):
        got = _choose([cloud], [probs], 0.5, min_points=n)
        assert got["min_points"] == 20 and got["scores"]["cr_det"] == 0.5
    with pytest.raises(ConfigError, match="min_points"):
        _choose([cloud], [probs], 0.5, min_points=(20, 0))
    with pytest.raises(ConfigError, match="radius_m"):
        _choose([cloud], [probs], 0.5, radius_m=(0.02,))


def test_detection_parameters_choose_the_gap_joining_that_makes_one_crack():
    # One crack of 70 points 1 cm apart with a 6 cm hole: two pieces at Δ_r 0.04 (cr_con 1/2);
    # a gap of 0.1 m joins them.
    xyz = np.vstack([LINE, LINE + [0.36, 0, 0]])
    cloud = _cloud(xyz, np.ones(60))
    got = _choose([cloud], [np.full(60, 0.6)], 0.5, gaps=(0.0, 0.1), seed_steps=(0,))
    assert got["join_gap"] == 0.1 and got["scores"]["cr_con"] == 1.0
    got = _choose([cloud], [np.full(60, 0.6)], 0.5, gaps=(0.0,), seed_steps=(0,))
    assert got["join_gap"] == 0.0 and got["scores"]["cr_con"] == 0.5


def test_calibration_counts_match_the_metrics_on_random_clusterings():
    from pointcrack3d.calibrate import _cluster_table, _table_counts
    from pointcrack3d.cluster import mean_probabilities
    from pointcrack3d.metrics import crack_metrics, point_metrics

    rng = np.random.default_rng(5)
    for trial in range(20):
        n = int(rng.integers(1, 400))
        truth = rng.integers(0, int(rng.integers(1, 8)), n)
        # Clusters that follow the truth in part, so that some hit and some do not.
        ids = np.where(rng.random(n) < 0.6, truth, rng.integers(0, 6, n))
        ids[rng.random(n) < 0.2] = 0
        probs = rng.random(n)
        table = _cluster_table(truth, ids, mean_probabilities(ids, probs))
        means = mean_probabilities(ids, probs)
        sizes = np.bincount(ids)
        for dp, n in itertools.product((0.0, 0.3, 0.5, 0.7), (1, 5, 20)):
            kept = np.where(means[ids] >= dp, ids, 0) if dp > 0 else ids
            kept = np.where(sizes[kept] >= n, kept, 0)
            m = crack_metrics(truth, kept)
            want = [m["n_true"], m["n_detected"], m["n_pred"], m["n_pred_hit"]]
            want.append(point_metrics(truth, kept)["tp"])
            con_sum = m["cr_con"] * m["n_detected"] if m["n_detected"] else 0.0
            got = _table_counts(table, dp, n)
            assert got[:5].tolist() == want, (trial, dp, n)
            assert got[5] == pytest.approx(con_sum) and got[6] == np.count_nonzero(kept)


def test_detection_parameters_choose_the_radius_and_seeds_that_part_two_cracks():
    # Crack A: 30 points 1 cm apart (prob 0.7). Crack B: 40 points, 5 cm on along the same
    # line, faint (0.45) but for its 5 points nearest A (0.7). One faint surface point (0.45)
    # halfway between the two. B needs Δ_H <= 0.45, which takes the surface point, which at
    # Δ_r = 0.04 joins A and B into one cluster that hits B alone (40 of 71 points).
    xyz = np.zeros((71, 3))
    xyz[:30, 0] = np.arange(30) * 0.01
    xyz[30, 0] = 0.315
    xyz[31:, 0] = 0.34 + np.arange(40) * 0.01
    cloud = _cloud(xyz, np.r_[np.full(30, 1), 0, np.full(40, 2)])
    probs = np.r_[np.full(30, 0.7), 0.45, np.full(5, 0.7), np.full(35, 0.45)]
    plain = _choose([cloud], [probs], 0.5, radii=(0.04,), seed_steps=(0,))
    assert plain["scores"]["cr_det"] == 0.5
    # Seeded growth parts them: Δ_H 0.42 and Δ_S 0.47 link only A and B's five strong points;
    # the faint ones join the nearer seeds.
    seeded = _choose([cloud], [probs], base=0.5, radii=(0.04,))
    assert (seeded["threshold"], seeded["seed_threshold"], seeded["radius"]) == (0.42, 0.47, 0.04)
    assert seeded["scores"]["cr_det"] == 1.0 and seeded["scores"]["cr_pre"] == 1.0
    # So does a shorter Δ_r, which leaves the surface point alone (and too small to keep).
    short = _choose([cloud], [probs], 0.5, radii=(0.04, 0.02), seed_steps=(0,))
    assert (short["threshold"], short["seed_threshold"], short["radius"]) == (0.42, 0.0, 0.02)
    assert short["scores"]["crack_score"] == 1.0 and short["scores"]["point_f1"] == 1.0


def test_best_threshold_on_a_hand_made_case():
    from pointcrack3d.train import best_threshold

    truth = np.array([1, 1, 1, 0, 0, 0, 0, 0])
    probs = np.array([0.9, 0.55, 0.45, 0.5, 0.3, 0.2, 0.1, 0.05])
    # any cut in (0.30, 0.45] takes the three crack points and one surface point: F1 = 6/7,
    # the best; the lowest such step is 0.31
    t, f1 = best_threshold(truth, probs)
    assert t == 0.31 and f1 == pytest.approx(6 / 7)
    t, f1 = best_threshold(np.array([1, 0]), np.array([0.8, 0.2]))
    assert t == 0.21 and f1 == 1.0  # ties go to the lowest threshold


def _crossings(n: int) -> PointCloud:
    """``n`` crossings 1 m apart: crack 2k+1, 0.6 m along x, crossed at its middle by crack
    2k+2, 0.3 m along y, points 5 mm apart."""
    one = np.c_[np.arange(-0.3, 0.3001, 0.005), np.zeros(121), np.zeros(121)]
    two = np.c_[np.full(61, 0.0025), np.arange(-0.15, 0.1501, 0.005), np.zeros(61)]
    xyz = np.vstack([np.vstack([one, two]) + [k, 0, 0] for k in range(n)])
    instance = np.concatenate([np.r_[np.full(121, 2 * k + 1), np.full(61, 2 * k + 2)]
                               for k in range(n)]).astype(np.int32)  # fmt: skip
    return PointCloud(xyz=xyz, labels=(instance > 0).astype(np.int32), instance=instance)


def test_calibration_splits_traces_where_that_finds_more_cracks():
    from pointcrack3d.calibrate import _split_choice, detection_scores, score_error

    # Eight crossings, all points certain: each one cluster, which hits its first crack alone
    # (2/3 of its points).
    cloud = _crossings(8)
    probs = np.ones(len(cloud))
    values = _choose([cloud], [probs], 0.5, radii=(0.02,), min_points=5)
    assert values["scores"]["cr_det"] == 0.5
    # Scored as choose_detection_parameters scores it
    unsplit = detection_scores([cloud], [probs], values["params"])
    assert unsplit == {k: v for k, v in values["scores"].items() if k != "best_threshold_f1"}
    angle, scores = _split_choice([cloud], [probs], values["params"], (0.0, 30.0, 45.0), 0.95, 16)
    assert angle == 30.0  # the first that finds both; off ranks lower
    assert scores["0"]["cr_det"] == 0.5 and scores["30"]["cr_det"] == 1.0
    assert scores["30"]["cr_pre"] == 1.0 and scores["30"]["recall"] == 1.0
    # crack score 0.75 -> 1 on 16 cracks: more than one standard error (0.108)
    assert scores["0"]["crack_score"] == pytest.approx(0.75)
    assert score_error(scores["0"], 16) == pytest.approx((0.75 * 0.25 / 16) ** 0.5)
    # One crossing: the same gain on two cracks is within one standard error (0.31): off
    one = _crossings(1)
    angle, scores = _split_choice(
        [one], [np.ones(len(one))], values["params"], (0.0, 30.0), 0.95, 2
    )
    assert angle == 0.0 and scores["30"]["cr_det"] == 1.0
    # Where splitting finds nothing more, it stays off
    lone = PointCloud(xyz=one.xyz[:121], labels=np.ones(121, np.int32),
                      instance=np.ones(121, np.int32))  # fmt: skip
    angle, _ = _split_choice([lone], [np.ones(121)], values["params"], (0.0, 30.0), 0.95, 1)
    assert angle == 0.0
