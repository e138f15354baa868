"""Scoring detect's labelled clouds against their truth (``pointcrack3d evaluate``).

A labelled cloud holds the input's truth (``labels``, and ``instance`` where the input had it)
beside detect's ``crack_prob`` and ``crack_id``. Point-wise scores are given twice: for the
final crack points (``crack_id > 0``, after clustering) and, prefixed ``raw_``, for the network's
points at ``crack_prob >= threshold`` before clustering. Crack-wise scores follow paper §IV-C;
"wide" cracks are judged by the max width that :func:`~pointcrack3d.measure.measure_cracks`
measures on the true crack points, so no hand measurement is needed; or by the widths of a
table (:func:`read_true_widths`: widths measured by hand, as the paper did, or the simulator's
``STEM.truth.cracks.csv``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError

#: A measured width agrees with the real one within this share of it ...
WIDTH_SHARE = 0.25
#: ... or within this many metres.
WIDTH_TOLERANCE = 0.005
#: Metrics shown by :func:`metrics_markdown`, in order.
SUMMARY = (
    "n_true", "n_pred", "count_ratio", "cr_det", "cr_det_wide", "cr_con", "cr_pre", "alpha",
    "median_length_ratio", "width_ok_share", "precision",
    "recall", "specificity", "f1", "raw_precision", "raw_recall", "raw_specificity", "raw_f1",
    "threshold", "width_source",
)  # fmt: skip


def _truth_and_prediction(cloud: PointCloud) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """True instances, predicted ids, probabilities and the measures of the true and of the
    predicted cracks of one labelled cloud."""
    from pointcrack3d.dataset import crack_instances
    from pointcrack3d.measure import measure_cracks, surface_near

    where = cloud.meta.get("path")
    for name in ("crack_id", "crack_prob"):
        if name not in cloud.fields:
            raise BadInputError(where, f"no '{name}' field: evaluate reads the output of detect")
    if cloud.labels is None:
        raise BadInputError(where, "no truth labels: give --label-field or --labels-file")
    truth = crack_instances(cloud).astype(np.int64)
    pred = np.asarray(cloud.fields["crack_id"]).astype(np.int64)
    probs = np.asarray(cloud.fields["crack_prob"], dtype=np.float32)
    real = measure_cracks(
        cloud.xyz, truth, probs=probs, surface_xyz=surface_near(cloud.xyz, truth > 0)
    )
    found = _detected_table(cloud, pred)
    if found is None:
        found = measure_cracks(
            cloud.xyz, pred, probs=probs, surface_xyz=surface_near(cloud.xyz, pred > 0)
        )
    return truth, pred, probs, (real, found)


def _detected_table(cloud: PointCloud, pred: np.ndarray) -> list | None:
    """The crack table detect wrote beside a labelled cloud (``NAME.cracks.json`` beside
    ``NAME.cracks.EXT``), when it has one row per predicted crack id; None otherwise (the
    predicted cracks are then measured again)."""
    from pointcrack3d.detect import detection_name
    from pointcrack3d.measure import read_crack_table

    path = cloud.meta.get("path")
    name = detection_name(path) if path else None
    if name is None:
        return None
    rows = read_crack_table(Path(path).parent / f"{name}.cracks.json")
    ids = np.unique(pred[pred > 0])
    if rows is None or sorted(r.id for r in rows) != ids.tolist():
        return None
    return rows


def _widths(measures) -> dict[int, float]:
    return {c.id: c.width_max_m for c in measures[0]}


def read_true_widths(path: str | Path) -> dict[int, float]:
    """Max width in metres of each real crack, by crack id, from a crack table.

    The table is CSV (a header row) or JSON (a list of objects) with at least the columns
    ``id`` and ``width_max_m``, as synth's ``STEM.truth.cracks.csv`` and detect's crack tables
    have; other columns are ignored.

    Raises:
        BadInputError: The file is missing or unreadable, lacks a column, or holds an id or
            width that is not a number (negative widths and repeated ids included).
    """
    return _read_column(path, "width_max_m", required=True)


def read_true_lengths(path: str | Path) -> dict[int, float]:
    """Length in metres of each real crack (branches included), by crack id, from the
    ``length_m`` column of a crack table as :func:`read_true_widths` reads it; empty when the
    table has no such column."""
    return _read_column(path, "length_m", required=False)


def _read_column(path: str | Path, column: str, required: bool) -> dict[int, float]:
    import csv
    import json

    path = Path(path)
    try:
        text = path.read_text()
        if path.suffix.lower() == ".json":
            records = json.loads(text)
            if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
                raise BadInputError(path, "a JSON crack table is a list of objects")
        else:
            records = list(csv.DictReader(text.splitlines()))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, csv.Error) as exc:
        raise BadInputError(path, f"cannot read the crack table: {exc}") from exc
    if not required and records and column not in records[0]:
        return {}
    out: dict[int, float] = {}
    for n, rec in enumerate(records, start=1):
        missing = [k for k in ("id", column) if rec.get(k) in (None, "")]
        if missing:
            raise BadInputError(path, f"row {n} has no {' or '.join(missing)}")
        try:
            cid, value = float(rec["id"]), float(rec[column])
        except (TypeError, ValueError):
            raise BadInputError(path, f"row {n}: id and {column} must be numbers") from None
        if cid != int(cid) or not np.isfinite(value) or value < 0:
            raise BadInputError(path, f"row {n}: bad id {rec['id']!r} or {column} {value!r}")
        if int(cid) in out:
            raise BadInputError(path, f"crack id {int(cid)} appears twice")
        out[int(cid)] = value
    return out


def _table_widths(measures, table, where) -> dict[int, float]:
    """The table's width of each measured real crack; every one must be in the table."""
    missing = [c.id for c in measures[0] if c.id not in table]
    if missing:
        raise BadInputError(where, f"the width table has no row for real crack(s) {missing[:10]}")
    return {c.id: table[c.id] for c in measures[0]}


def width_agrees(found: float, real: float) -> bool:
    """Whether a measured width is within 25 % or 5 mm of the real one."""
    return abs(found - real) <= max(WIDTH_SHARE * real, WIDTH_TOLERANCE)


def _real_cracks(truth, pred, measures, alpha, table=None, lengths=None) -> list[dict[str, Any]]:
    """One row per real crack (:func:`evaluate_clouds`)."""
    from pointcrack3d.metrics import real_crack_hits

    real, found = measures
    hits = real_crack_hits(truth, pred, alpha=alpha)
    by_id = {c.id: c for c in found}
    rows = []
    for c, points, n_hits, best in zip(
        real, hits["found_points"], hits["n_hits"], hits["best_hit"], strict=True
    ):
        width = table[c.id] if table is not None else c.width_max_m
        length = lengths[c.id] if lengths else c.total_length_m
        match = by_id.get(int(best))
        rows.append({
            "id": c.id,
            "n_points": c.n_points,
            "length_m": length,
            "width_max_m": c.width_max_m,
            "true_width_max_m": table[c.id] if table is not None else np.nan,
            "points_per_m": c.n_points / length if length > 0 else np.nan,
            "mean_prob": c.mean_prob,
            "found_points": int(points),
            "n_hits": int(n_hits),
            "detected": int(n_hits > 0),
            "pred_id": match.id if match else 0,
            "pred_length_m": match.total_length_m if match else np.nan,
            "pred_width_max_m": match.width_max_m if match else np.nan,
            "length_ratio": match.total_length_m / length if match and length > 0 else np.nan,
            "width_ok": int(width_agrees(match.width_max_m, width)) if match else 0,
        })  # fmt: skip
    return rows


def _pair_scores(tables: Sequence[Sequence[Mapping[str, Any]]]) -> dict[str, float]:
    """Median length ratio and the share of widths that agree, over the matched pairs."""
    pairs = [r for t in tables for r in t if r["pred_id"]]
    ratios = [r["length_ratio"] for r in pairs if np.isfinite(r["length_ratio"])]
    return {
        "n_pairs": len(pairs),
        "median_length_ratio": float(np.median(ratios)) if ratios else np.nan,
        "width_ok_share": float(np.mean([r["width_ok"] for r in pairs])) if pairs else np.nan,
    }


def _scores(truth, pred, probs, widths, alpha, wide, threshold) -> dict[str, Any]:
    from pointcrack3d.metrics import best_threshold, crack_metrics, point_metrics

    out: dict[str, Any] = {}
    out.update(crack_metrics(truth, pred, alpha=alpha, true_widths=widths, wide=wide))
    out["count_ratio"] = out["n_pred"] / out["n_true"] if out["n_true"] else np.nan
    out.update(point_metrics(truth, pred))
    out.update({f"raw_{k}": v for k, v in point_metrics(truth, probs >= threshold).items()})
    out["threshold"] = float(threshold)
    # What the operating point costs: the point F1 one threshold on the probabilities reaches.
    out["best_threshold"], out["best_threshold_f1"] = best_threshold(truth > 0, probs)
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
    scores = _scores(truth, pred, probs, _widths(measures), alpha, wide, threshold)
    pairs = _pair_scores([_real_cracks(truth, pred, measures, alpha)])
    return {**scores, **pairs, "width_source": "measured"}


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
    true_widths: Sequence[Mapping[int, float]] | None = None,
    true_lengths: Sequence[Mapping[int, float]] | None = None,
) -> tuple[list[dict[str, Any]], list[list[dict[str, Any]]]]:
    """The rows of :func:`evaluate_many`, and per cloud a table of its real cracks.

    ``true_widths``: per cloud, the max width of each of its real cracks by id (e.g. from
    :func:`read_true_widths`), to judge which are wide by and to compare the widths with in
    place of the measured widths; every row then says ``width_source`` "table", else
    "measured". ``true_lengths``: likewise the lengths (:func:`read_true_lengths`; empty
    mappings are ignored), else those measured on the real cracks' points.

    Each real-crack row holds the crack's ``id``, ``n_points``, ``length_m`` (the table's, or
    measured on its true points, branches included), ``width_max_m`` (measured on its true
    points), ``true_width_max_m`` (the table's, NaN without one), ``points_per_m`` (points per
    metre of trace: how densely the scan sampled it), ``mean_prob`` (of its points),
    ``found_points`` (its points in a predicted crack), ``n_hits`` (predicted cracks hitting it
    under the α rule), ``detected`` (1 when ``n_hits`` > 0), and the predicted crack matched to
    it (the hit with most of its points; 0 when missed): ``pred_id``, ``pred_length_m`` and
    ``pred_width_max_m`` as detect measures them, ``length_ratio`` (predicted / real) and
    ``width_ok`` (1 when the widths agree within 25 % or 5 mm). Each scores row adds
    ``count_ratio`` (predicted / real cracks), ``n_pairs``, ``median_length_ratio`` and
    ``width_ok_share`` over the matched pairs.
    """
    for name, given in (("width", true_widths), ("length", true_lengths)):
        if given is not None and len(given) != len(clouds):
            raise BadInputError(
                None, f"{len(given)} {name} table(s) for {len(clouds)} cloud(s): give one each"
            )
    parts = [_truth_and_prediction(c) for c in clouds]
    tabled = true_widths or [None] * len(clouds)
    lengths = true_lengths or [None] * len(clouds)
    widths = [
        _widths(measures) if t is None else _table_widths(measures, t, c.meta.get("path"))
        for c, (_, _, _, measures), t in zip(clouds, parts, tabled, strict=True)
    ]
    source = {"width_source": "measured" if true_widths is None else "table"}
    tables = [
        _real_cracks(truth, pred, measures, alpha, None if t is None else w, ln)
        for (truth, pred, _, measures), t, w, ln in zip(parts, tabled, widths, lengths, strict=True)
    ]
    rows = [
        {"cloud": str(c.meta.get("path", i)),
         **_scores(truth, pred, prob, w, alpha, wide, threshold), **_pair_scores([t]), **source}
        for i, (c, (truth, pred, prob, _), w, t) in enumerate(
            zip(clouds, parts, widths, tables, strict=True))
    ]  # fmt: skip
    if len(parts) > 1:
        from pointcrack3d.metrics import pool_instances

        truths, shifts = pool_instances([truth for truth, _, _, _ in parts])
        preds, _ = pool_instances([pred for _, pred, _, _ in parts])
        pooled_widths = {k + shift: v for w, shift in zip(widths, shifts, strict=True)
                         for k, v in w.items()}  # fmt: skip
        pooled = _scores(truths, preds, np.concatenate([prob for _, _, prob, _ in parts]),
                         pooled_widths, alpha, wide, threshold)  # fmt: skip
        rows.append({"cloud": "all", **pooled, **_pair_scores(tables), **source})
    return rows, tables


#: Columns of the real-crack table (:func:`evaluate_clouds`, :func:`write_real_cracks`).
REAL_CRACK_COLUMNS = (
    "id", "n_points", "length_m", "width_max_m", "true_width_max_m", "points_per_m",
    "mean_prob", "found_points", "n_hits", "detected", "pred_id", "pred_length_m",
    "pred_width_max_m", "length_ratio", "width_ok",
)  # fmt: skip


def write_real_cracks(
    rows: Sequence[Mapping[str, Any]], path: str | Path, *, overwrite: bool = False
) -> Path:
    """Write one cloud's real-crack table (:func:`evaluate_clouds`) as CSV, one row per crack."""
    from pointcrack3d.io.atomic import write_csv
    from pointcrack3d.metrics import number_text as cell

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
