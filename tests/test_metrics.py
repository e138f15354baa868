"""Tests of point-wise and crack-wise metrics on tiny hand-made cases with exact answers."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from pointcrack3d.errors import BadInputError, OutputExistsError
from pointcrack3d.metrics import crack_metrics, point_metrics, real_crack_hits, write_metrics


def test_point_metrics_exact():
    truth = np.array([1, 1, 1, 0, 0, 0, 0, 2])
    pred = np.array([1, 0, 3, 1, 0, 0, 0, 0])
    m = point_metrics(truth, pred)
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (2, 1, 2, 3)
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == pytest.approx(2 / 4)
    assert m["specificity"] == pytest.approx(3 / 4)
    assert m["f1"] == pytest.approx(2 * 2 / (2 * 2 + 1 + 2))


def test_point_metrics_zero_over_zero_is_nan():
    m = point_metrics(np.zeros(4, int), np.zeros(4, int))
    assert math.isnan(m["precision"]) and math.isnan(m["recall"]) and math.isnan(m["f1"])
    assert m["specificity"] == 1.0 and m["tn"] == 4
    with pytest.raises(BadInputError):
        point_metrics(np.zeros(3), np.zeros(4))


def instances(*groups: tuple[int, int]) -> np.ndarray:
    """Per-point ids from (id, count) runs."""
    return np.concatenate([np.full(n, i) for i, n in groups])


def test_undetected_crack():
    # Crack 1 is found, crack 2 (points 10..19) has no prediction at all.
    truth = instances((1, 10), (2, 10), (0, 10))
    pred = instances((1, 10), (0, 20))
    m = crack_metrics(truth, pred)
    assert m["cr_det"] == 0.5 and m["n_detected"] == 1 and m["n_true"] == 2
    assert m["cr_con"] == 1.0 and m["cr_con_all"] == 0.5
    assert m["cr_pre"] == 1.0 and m["alpha"] == 0.5


def test_crack_split_in_three():
    truth = instances((1, 30), (0, 10))
    pred = instances((1, 10), (2, 10), (3, 10), (0, 10))
    m = crack_metrics(truth, pred)
    assert m["cr_det"] == 1.0
    assert m["cr_con"] == pytest.approx(1 / 3) and m["cr_con_all"] == pytest.approx(1 / 3)
    assert m["cr_pre"] == 1.0 and m["n_pred"] == 3 and m["n_pred_hit"] == 3


def test_false_cluster():
    truth = instances((1, 10), (0, 20))
    pred = instances((1, 10), (2, 10), (0, 10))  # cluster 2 lies on surface only
    m = crack_metrics(truth, pred)
    assert m["cr_det"] == 1.0 and m["cr_con"] == 1.0
    assert m["cr_pre"] == 0.5 and m["n_pred"] == 2 and m["n_pred_hit"] == 1


def test_cluster_touching_two_cracks_and_alpha():
    # One predicted cluster of 10 points: 5 in crack 1, 5 in crack 2 (exactly alpha = 0.5).
    truth = instances((1, 5), (2, 5), (1, 5), (2, 5))
    pred = instances((1, 10), (0, 10))
    m = crack_metrics(truth, pred, alpha=0.5)
    # Exactly half counts (>=), so it hits both cracks; it is one hitting cluster for cr_pre.
    assert m["cr_det"] == 1.0 and m["n_detected"] == 2
    assert m["cr_con"] == 1.0 and m["cr_pre"] == 1.0
    m = crack_metrics(truth, pred, alpha=0.6)
    assert m["cr_det"] == 0.0 and m["cr_pre"] == 0.0 and math.isnan(m["cr_con"])
    assert m["cr_con_all"] == 0.0 and m["alpha"] == 0.6
    # 6 of 10 in crack 1: hits crack 1 only at 0.6, nothing at 0.7.
    pred = np.zeros(20, int)
    pred[[0, 1, 2, 3, 4, 10, 5, 6, 7, 8]] = 1
    assert crack_metrics(truth, pred, alpha=0.6)["n_detected"] == 1
    assert crack_metrics(truth, pred, alpha=0.7)["n_detected"] == 0


def test_real_crack_hits_one_crack_at_a_time():
    # Crack 1 split in two, crack 3 found by a cluster that is mostly surface (a miss, though
    # 4 of its points are in a predicted crack), crack 7 not touched.
    truth = instances((1, 10), (3, 4), (0, 6), (7, 5), (0, 5))
    pred = instances((1, 5), (2, 5), (3, 10), (0, 10))
    h = real_crack_hits(truth, pred)
    assert h["id"].tolist() == [1, 3, 7]
    assert h["n_points"].tolist() == [10, 4, 5]
    assert h["found_points"].tolist() == [10, 4, 0]
    assert h["n_hits"].tolist() == [2, 0, 0]
    assert h["detected"].tolist() == [True, False, False]
    assert h["best_hit"].tolist() == [1, 0, 0]  # 5 points each: the lower id
    m = crack_metrics(truth, pred)
    assert h["detected"].mean() == m["cr_det"]
    assert np.sum(1 / h["n_hits"][h["detected"]]) / h["detected"].sum() == m["cr_con"]
    # At alpha 0.4 the surface-heavy cluster (4 of 10 in crack 3) hits crack 3.
    assert real_crack_hits(truth, pred, alpha=0.4)["n_hits"].tolist() == [2, 1, 0]
    assert real_crack_hits(truth, pred, alpha=0.4)["best_hit"].tolist() == [1, 3, 0]
    uneven = instances((1, 10), (0, 5))
    assert real_crack_hits(uneven, instances((2, 3), (1, 7), (0, 5)))["best_hit"].tolist() == [1]
    with pytest.raises(BadInputError, match="alpha"):
        real_crack_hits(truth, pred, alpha=1.5)


def test_real_crack_hits_matches_crack_metrics_on_random_data():
    rng = np.random.default_rng(3)
    for _ in range(20):
        truth = rng.integers(0, 6, 300) * (rng.random(300) < 0.5)
        pred = rng.integers(0, 9, 300) * (rng.random(300) < 0.4)
        for alpha in (0.3, 0.5, 0.8):
            h = real_crack_hits(truth, pred, alpha=alpha)
            m = crack_metrics(truth, pred, alpha=alpha)
            assert h["detected"].sum() == m["n_detected"]
            assert h["found_points"].sum() == point_metrics(truth, pred)["tp"]


def test_overlap_counted_against_predicted_size_not_crack_size():
    # A big predicted cluster covering a small crack plus much surface does not hit it.
    truth = instances((1, 4), (0, 16))
    pred = instances((1, 20))
    assert crack_metrics(truth, pred)["cr_det"] == 0.0
    # A small predicted cluster inside a big crack does.
    truth = instances((1, 20))
    pred = instances((1, 2), (0, 18))
    assert crack_metrics(truth, pred)["cr_det"] == 1.0


def test_wide_and_small_cracks():
    truth = instances((1, 10), (2, 600), (3, 10))
    pred = instances((0, 10), (1, 600), (2, 10))
    m = crack_metrics(truth, pred, true_widths={1: 0.01, 2: 0.05, 3: 0.03}, wide=0.03)
    assert m["n_wide"] == 2 and m["cr_det_wide"] == 1.0
    assert m["n_small"] == 2 and m["cr_det_small"] == 0.5
    assert m["cr_det"] == pytest.approx(2 / 3)
    m = crack_metrics(truth, pred)
    assert math.isnan(m["cr_det_wide"]) and m["n_wide"] == 0
    with pytest.raises(BadInputError, match="width"):
        crack_metrics(truth, pred, true_widths={1: 0.01})


def test_empty_and_bad_input():
    m = crack_metrics(np.zeros(5, int), np.zeros(5, int))
    assert m["n_true"] == 0 and m["n_pred"] == 0
    assert math.isnan(m["cr_det"]) and math.isnan(m["cr_pre"]) and math.isnan(m["cr_con"])
    with pytest.raises(BadInputError, match="alpha"):
        crack_metrics(np.zeros(5, int), np.zeros(5, int), alpha=0.0)
    with pytest.raises(BadInputError):
        crack_metrics(np.zeros(5, int), np.zeros(4, int))


def test_write_metrics_round_trip(tmp_path):
    m = {"cr_det": 0.75, "cr_con": math.nan, "n_true": 4, "alpha": 0.5}
    paths = write_metrics(m, tmp_path / "run" / "metrics")
    assert [p.suffix for p in paths] == [".md", ".csv", ".json"]
    assert json.loads(paths[2].read_text()) == {
        "cr_det": 0.75,
        "cr_con": None,
        "n_true": 4,
        "alpha": 0.5,
    }
    rows = list(csv.reader(paths[1].open()))
    assert rows == [["cr_det", "cr_con", "n_true", "alpha"], ["0.75", "nan", "4", "0.5"]]
    md = paths[0].read_text().splitlines()
    assert md[0] == "| metric | value |" and "| cr_det | 0.75 |" in md and len(md) == 6
    with pytest.raises(OutputExistsError):
        write_metrics(m, tmp_path / "run" / "metrics", formats=("json",))
    write_metrics({"x": 1}, tmp_path / "run" / "metrics", formats=("json",), overwrite=True)
    assert json.loads(paths[2].read_text()) == {"x": 1}
    with pytest.raises(BadInputError, match="format"):
        write_metrics(m, tmp_path / "m", formats=("xlsx",))


def test_pool_instances_shifts_each_cloud_past_the_ones_before():
    from pointcrack3d.metrics import pool_instances

    ids, shifts = pool_instances([np.array([0, 2, 1, 2]), np.array([], int), np.array([1, 0, 3])])
    assert ids.tolist() == [0, 2, 1, 2, 1 + 2, 0, 3 + 2]
    assert shifts == [0, 2, 2]
    assert ids.dtype == np.int64
    empty, none = pool_instances([])
    assert empty.size == 0 and none == []
