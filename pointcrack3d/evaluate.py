"""Scoring detect's labelled clouds against their truth (``pointcrack3d evaluate``).

A labelled cloud holds the input's truth (``labels``, and ``instance`` where the input had it)
beside detect's ``crack_prob`` and ``crack_id``. Point-wise scores are given twice: for the
final crack points (``crack_id > 0``, after clustering) and, prefixed ``raw_``, for the network's
points at ``crack_prob >= threshold`` before clustering. Crack-wise scores follow paper §IV-C;
"wide" cracks are judged by the max width that :func:`~pointcrack3d.measure.measure_cracks`
measures on the true crack points, so no hand measurement is needed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError

#: Metrics shown by :func:`metrics_markdown`, in order.
SUMMARY = (
    "n_true", "n_pred", "cr_det", "cr_det_wide", "cr_con", "cr_pre", "alpha", "precision",
    "recall", "specificity", "f1", "raw_precision", "raw_recall", "raw_specificity", "raw_f1",
    "threshold",
)  # fmt: skip


def _truth_and_prediction(cloud: PointCloud) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """True instances, predicted ids, probabilities and true max widths of one labelled cloud."""
    from pointcrack3d.measure import measure_cracks, surface_near
    from pointcrack3d.train import crack_instances

    where = cloud.meta.get("path")
    for name in ("crack_id", "crack_prob"):
        if name not in cloud.fields:
            raise BadInputError(where, f"no '{name}' field: evaluate reads the output of detect")
    if cloud.labels is None:
        raise BadInputError(where, "no truth labels: give --label-field or --labels-file")
    truth = crack_instances(cloud).astype(np.int64)
    pred = np.asarray(cloud.fields["crack_id"]).astype(np.int64)
    probs = np.asarray(cloud.fields["crack_prob"], dtype=np.float32)
    surface = surface_near(cloud.xyz, truth > 0)
    widths = {c.id: c.width_max_m for c in measure_cracks(cloud.xyz, truth, surface_xyz=surface)}
    return truth, pred, probs, widths


def _scores(truth, pred, probs, widths, alpha, wide, threshold) -> dict[str, Any]:
    from pointcrack3d.metrics import crack_metrics, point_metrics

    out: dict[str, Any] = {}
    out.update(crack_metrics(truth, pred, alpha=alpha, true_widths=widths, wide=wide))
    out.update(point_metrics(truth, pred))
    out.update({f"raw_{k}": v for k, v in point_metrics(truth, probs >= threshold).items()})
    out["threshold"] = float(threshold)
    return out


def evaluate_detection(
    cloud: PointCloud,
    *,
    alpha: float = 0.5,
    wide: float = 0.03,
    threshold: float = 0.59,
) -> dict[str, Any]:
    """Point-wise and crack-wise scores of one labelled cloud.

    Args:
        cloud: A cloud written by detect: truth ``labels`` (and ``instance``), fields
            ``crack_id`` and ``crack_prob``.
        alpha: Overlap share for a predicted crack to hit a real one.
        wide: Max width in metres from which a crack counts as wide (``cr_det_wide``).
        threshold: Δ_H for the ``raw_`` point-wise scores.
    """
    return _scores(*_truth_and_prediction(cloud), alpha, wide, threshold)


def evaluate_many(
    clouds: Sequence[PointCloud],
    *,
    alpha: float = 0.5,
    wide: float = 0.03,
    threshold: float = 0.59,
) -> list[dict[str, Any]]:
    """One row of scores per cloud and, for several clouds, a last row "all" pooling them.

    The pooled row counts every point and every crack of every cloud once (crack ids are
    offset so that cracks of different clouds never mix).
    """
    parts = [_truth_and_prediction(c) for c in clouds]
    rows = [
        {"cloud": str(c.meta.get("path", i)), **_scores(*p, alpha, wide, threshold)}
        for i, (c, p) in enumerate(zip(clouds, parts, strict=True))
    ]
    if len(parts) > 1:
        truths, preds, probs, widths = [], [], [], {}
        t_off = p_off = 0
        for truth, pred, prob, width in parts:
            truths.append(np.where(truth > 0, truth + t_off, 0))
            preds.append(np.where(pred > 0, pred + p_off, 0))
            probs.append(prob)
            widths.update({k + t_off: v for k, v in width.items()})
            t_off += int(truth.max(initial=0))
            p_off += int(pred.max(initial=0))
        pooled = _scores(np.concatenate(truths), np.concatenate(preds), np.concatenate(probs),
                         widths, alpha, wide, threshold)  # fmt: skip
        rows.append({"cloud": "all", **pooled})
    return rows


def _text(value: Any) -> str:
    if isinstance(value, float | np.floating):
        return "nan" if not np.isfinite(value) else f"{float(value):.3f}"
    return str(value)


def metrics_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table: one row per summary metric, one column per evaluated cloud."""
    names = [str(r.get("cloud", i)) for i, r in enumerate(rows)]
    lines = ["| metric | " + " | ".join(names) + " |", "| --- |" + " --: |" * len(rows)]
    for key in SUMMARY:
        lines.append(f"| {key} | " + " | ".join(_text(r.get(key, "")) for r in rows) + " |")
    return "\n".join(lines)
