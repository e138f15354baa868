"""evaluate on labelled clouds: truth + detect's fields -> point and crack scores."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.evaluate import evaluate_detection, evaluate_many, metrics_markdown


def _labelled(shift: float = 0.0) -> PointCloud:
    """Two 4 cm-wide true cracks on a 1 cm grid; crack 1 found whole, crack 2 missed,
    one false cluster."""
    i, j = (a.ravel() for a in np.meshgrid(np.arange(100), np.arange(100), indexing="ij"))
    xyz = np.c_[i * 0.01 + shift, j * 0.01, np.zeros(i.size)]
    inst = np.zeros(i.size, np.int32)
    inst[(i >= 18) & (i < 22)] = 1
    inst[(i >= 58) & (i < 62)] = 2
    pred = np.where(inst == 1, 1, 0).astype(np.int32)
    pred[(i >= 89) & (i < 92) & (j < 30)] = 2
    prob = np.where(pred > 0, 0.9, 0.1).astype(np.float32)
    return PointCloud(xyz=xyz, labels=(inst > 0).astype(np.int32), instance=inst,
                      fields={"crack_id": pred, "crack_prob": prob})  # fmt: skip


def test_scores_of_a_hand_made_detection():
    m = evaluate_detection(_labelled())
    assert m["n_true"] == 2 and m["n_pred"] == 2
    assert m["cr_det"] == 0.5 and m["cr_pre"] == 0.5 and m["cr_con"] == 1.0
    assert m["alpha"] == 0.5
    n1 = int((_labelled().instance == 1).sum())
    assert m["tp"] == n1 and m["fn"] == n1  # the two cracks have the same size
    assert m["recall"] == 0.5
    assert m["cr_det_wide"] == 0.5  # both cracks are 4 cm wide, measured on the points


def test_pooled_row_counts_every_crack_once():
    rows = evaluate_many([_labelled(), _labelled(shift=5.0)])
    assert [r["cloud"] for r in rows][-1] == "all"
    assert rows[-1]["n_true"] == 4 and rows[-1]["n_pred"] == 4
    assert rows[-1]["cr_det"] == 0.5 and rows[-1]["tp"] == 2 * rows[0]["tp"]
    table = metrics_markdown(rows)
    assert table.count("\n") >= 10 and "| cr_det |" in table


def test_needs_detect_fields_and_truth():
    cloud = _labelled()
    with pytest.raises(BadInputError, match="crack_id"):
        evaluate_detection(PointCloud(xyz=cloud.xyz, labels=cloud.labels))
    bare = PointCloud(xyz=cloud.xyz, fields=dict(cloud.fields))
    with pytest.raises(BadInputError, match="truth labels"):
        evaluate_detection(bare)
