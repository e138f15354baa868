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
from pathlib import Path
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


def _truth_and_prediction(cloud: PointCloud) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """True instances, predicted ids, probabilities and the measures of the true cracks of one
    labelled cloud."""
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
    return truth, pred, probs, measure_cracks(cloud.xyz, truth, probs=probs, surface_xyz=surface)


def _widths(measures) -> dict[int, float]:
    return {c.id: c.width_max_m for c in measures}


def _real_cracks(truth, pred, measures, alpha) -> list[dict[str, Any]]:
    from pointcrack3d.metrics import real_crack_hits

    hits = real_crack_hits(truth, pred, alpha=alpha)
    rows = []
    for c, found, n_hits in zip(measures, hits["found_points"], hits["n_hits"], strict=True):
        rows.append({
            "id": c.id,
            "n_points": c.n_points,
            "length_m": c.length_m,
            "width_max_m": c.width_max_m,
            "points_per_m": c.n_points / c.length_m if c.length_m > 0 else np.nan,
            "mean_prob": c.mean_prob,
            "found_points": int(found),
            "n_hits": int(n_hits),
            "detected": int(n_hits > 0),
        })  # fmt: skip
    return rows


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
    truth, pred, probs, measures = _truth_and_prediction(cloud)
    return _scores(truth, pred, probs, _widths(measures), alpha, wide, threshold)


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
    return evaluate_clouds(clouds, alpha=alpha, wide=wide, threshold=threshold)[0]


def evaluate_clouds(
    clouds: Sequence[PointCloud],
    *,
    alpha: float = 0.5,
    wide: float = 0.03,
    threshold: float = 0.59,
) -> tuple[list[dict[str, Any]], list[list[dict[str, Any]]]]:
    """The rows of :func:`evaluate_many`, and per cloud a table of its real cracks.

    Each real-crack row holds the crack's ``id``, ``n_points``, ``length_m``, ``width_max_m``
    (measured on its true points), ``points_per_m`` (points per metre of trace: how densely
    the scan sampled it), ``mean_prob`` (of its points), ``found_points`` (its points in a
    predicted crack), ``n_hits`` (predicted cracks hitting it under the α rule) and
    ``detected`` (1 when ``n_hits`` > 0): which cracks were missed, and what they share.
    """
    parts = [_truth_and_prediction(c) for c in clouds]
    rows = [
        {"cloud": str(c.meta.get("path", i)),
         **_scores(truth, pred, prob, _widths(measures), alpha, wide, threshold)}
        for i, (c, (truth, pred, prob, measures)) in enumerate(zip(clouds, parts, strict=True))
    ]  # fmt: skip
    tables = [_real_cracks(truth, pred, measures, alpha) for truth, pred, _, measures in parts]
    if len(parts) > 1:
        from pointcrack3d.metrics import pool_instances

        truths, shifts = pool_instances([truth for truth, _, _, _ in parts])
        preds, _ = pool_instances([pred for _, pred, _, _ in parts])
        widths = {k + shift: v for (_, _, _, measures), shift in zip(parts, shifts, strict=True)
                  for k, v in _widths(measures).items()}  # fmt: skip
        pooled = _scores(truths, preds, np.concatenate([prob for _, _, prob, _ in parts]),
                         widths, alpha, wide, threshold)  # fmt: skip
        rows.append({"cloud": "all", **pooled})
    return rows, tables


#: Columns of the real-crack table (:func:`evaluate_clouds`, :func:`write_real_cracks`).
REAL_CRACK_COLUMNS = (
    "id", "n_points", "length_m", "width_max_m", "points_per_m", "mean_prob", "found_points",
    "n_hits", "detected",
)  # fmt: skip


def write_real_cracks(
    rows: Sequence[Mapping[str, Any]], path: str | Path, *, overwrite: bool = False
) -> Path:
    """Write one cloud's real-crack table (:func:`evaluate_clouds`) as CSV, one row per crack."""
    from pointcrack3d.io.atomic import write_csv
    from pointcrack3d.metrics import _text as cell  # the metrics tables' number format

    cells = ([cell(row[k]) for k in REAL_CRACK_COLUMNS] for row in rows)
    return write_csv(path, REAL_CRACK_COLUMNS, cells, overwrite=overwrite)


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
