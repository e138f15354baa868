"""Point-wise and crack-wise detection metrics (paper §IV-C), and their tables.

Point-wise: a point is a crack point when its value is non-zero (labels 0/1 or instance ids).
Ratios whose denominator is zero (e.g. precision with no predicted crack point) are NaN:
undefined, not zero, so an empty prediction never looks perfect or worst.

Crack-wise: a predicted instance *hits* a real crack when at least ``alpha * |predicted
instance|`` of its points lie in that crack (``alpha`` in (0, 1], default 0.5, always reported).
With ``alpha <= 0.5`` one predicted instance may hit two cracks (e.g. exactly half its points in
each); it then counts as a hit for both cracks, and once for ``cr_pre``.

- ``cr_det``: share of real cracks hit by at least one predicted instance.
- ``cr_con``: mean over *detected* real cracks of 1 / (number of predicted instances hitting
  it), as the paper reports it; ``cr_con_all`` is the same sum divided by all real cracks
  (undetected ones add 0), Eq. (5) taken literally.
- ``cr_pre``: predicted instances that hit some real crack / all predicted instances.
- ``cr_det_wide``: ``cr_det`` over real cracks with max width >= ``wide`` (3 cm in the paper);
  ``cr_det_small``: over real cracks with <= ``small_points`` points (500 in the paper).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointcrack3d.errors import BadInputError
from pointcrack3d.io.atomic import atomic_path

__all__ = [
    "best_threshold",
    "crack_metrics",
    "point_metrics",
    "pool_instances",
    "real_crack_hits",
    "write_metrics",
]


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den else math.nan


def _as_1d(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 1:
        raise BadInputError(None, f"{name} must be one value per point, shape (N,), got {a.shape}")
    return a


def pool_instances(parts: Sequence[np.ndarray]) -> tuple[np.ndarray, list[int]]:
    """Instance ids of several clouds as one array, for scores pooled over the clouds.

    Each part's non-zero ids are shifted past the largest id of the parts before it, so that
    instances of different clouds never share an id; 0 (no instance) stays 0.

    Returns:
        The pooled ids (int64) and the shift given to each part.
    """
    pooled, shifts, shift = [], [], 0
    for ids in parts:
        ids = np.asarray(ids, dtype=np.int64)
        pooled.append(np.where(ids > 0, ids + shift, 0))
        shifts.append(shift)
        shift += int(ids.max(initial=0))
    return (np.concatenate(pooled) if pooled else np.zeros(0, np.int64)), shifts


def point_metrics(truth: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Point-wise precision, recall, specificity and F1 (paper Eq. 2–3).

    Args:
        truth: True crack labels or instance ids, (N,); non-zero = crack.
        pred: Predicted labels or crack ids, (N,); non-zero = crack.

    Returns:
        ``precision``, ``recall``, ``specificity``, ``f1`` (NaN when 0/0) and the integer
        counts ``tp``, ``fp``, ``fn``, ``tn``.
    """
    truth = _as_1d(truth, "truth") != 0
    pred = _as_1d(pred, "pred") != 0
    if truth.shape != pred.shape:
        raise BadInputError(None, f"truth has {truth.size} points but pred has {pred.size}")
    tp = int(np.count_nonzero(truth & pred))
    fp = int(np.count_nonzero(~truth & pred))
    fn = int(np.count_nonzero(truth & ~pred))
    tn = int(truth.size - tp - fp - fn)
    return {
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "specificity": _ratio(tn, tn + fp),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn),
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
    }


def best_threshold(truth: np.ndarray, probs: np.ndarray) -> tuple[float, float]:
    """The probability threshold (0.01 steps) with the best point F1, and that F1.

    Ties go to the lowest threshold (more recall), as missed cracks cost more than false ones.
    """
    truth = np.asarray(truth).reshape(-1) > 0
    probs = np.asarray(probs, dtype=np.float64).reshape(-1)
    grid = np.round(np.arange(0.01, 1.0, 0.01), 2)
    bins = np.clip(np.floor(probs * 100 + 1e-9).astype(np.int64), 0, 100)
    pos = np.bincount(bins[truth], minlength=101)[::-1].cumsum()[::-1]  # count of >= bin
    neg = np.bincount(bins[~truth], minlength=101)[::-1].cumsum()[::-1]
    k = np.arange(1, 100)
    tp, fp = pos[k], neg[k]
    fn = truth.sum() - tp
    f1 = np.where(tp > 0, 2 * tp / np.maximum(2 * tp + fp + fn, 1), 0.0)
    i = int(np.argmax(f1))
    return float(grid[i]), float(f1[i])


def _checked(true_instance, pred_ids, alpha) -> tuple[np.ndarray, np.ndarray, float]:
    """Both id arrays as int64 of one shape, and alpha in (0, 1]."""
    true_instance = _as_1d(true_instance, "true_instance").astype(np.int64)
    pred_ids = _as_1d(pred_ids, "pred_ids").astype(np.int64)
    if true_instance.shape != pred_ids.shape:
        raise BadInputError(
            None, f"true_instance has {true_instance.size} points but pred_ids has {pred_ids.size}"
        )
    alpha = float(alpha)
    if not 0.0 < alpha <= 1.0:
        raise BadInputError(None, f"alpha must be in (0, 1], got {alpha!r}")
    return true_instance, pred_ids, alpha


def _hits(true_instance: np.ndarray, pred_ids: np.ndarray, alpha: float):
    """Hit pairs (pred id, true id) and the points each pair shares, plus the ids of both
    sides."""
    true_ids = np.unique(true_instance[true_instance != 0])
    pred_all = np.unique(pred_ids[pred_ids != 0])
    both = (true_instance != 0) & (pred_ids != 0)
    pairs, counts = np.unique(
        np.stack([pred_ids[both], true_instance[both]], axis=1), axis=0, return_counts=True
    )
    pairs = pairs.reshape(-1, 2)
    pred_size = dict(zip(*np.unique(pred_ids[pred_ids != 0], return_counts=True), strict=True))
    sizes = np.array([pred_size[p] for p in pairs[:, 0]], dtype=np.float64)
    hit = counts >= alpha * sizes
    return pairs[hit], counts[hit], true_ids, pred_all


def crack_metrics(
    true_instance: np.ndarray,
    pred_ids: np.ndarray,
    alpha: float = 0.5,
    true_widths: Mapping[int, float] | None = None,
    wide: float = 0.03,
    small_points: int = 500,
) -> dict[str, float]:
    """Crack-wise detection rate, continuity and precision (paper §IV-C, Eq. 4–6).

    Args:
        true_instance: Real crack instance per point, (N,); 0 = no crack.
        pred_ids: Predicted crack id per point, (N,); 0 = no crack.
        alpha: Overlap share in (0, 1] for a predicted instance to hit a real crack.
        true_widths: Max width in metres of each real crack, by id (for ``cr_det_wide``).
        wide: Width at or above which a crack counts as wide.
        small_points: Point count at or below which a crack counts as small.

    Returns:
        ``cr_det``, ``cr_con``, ``cr_con_all``, ``cr_pre``, ``cr_det_wide``, ``cr_det_small``
        (NaN when their denominator is 0), ``alpha``, ``wide``, ``small_points`` and the counts
        ``n_true``, ``n_pred``, ``n_detected``, ``n_pred_hit``, ``n_wide``, ``n_small``.
    """
    true_instance, pred_ids, alpha = _checked(true_instance, pred_ids, alpha)
    hits, _, true_ids, pred_all = _hits(true_instance, pred_ids, alpha)

    hit_true, n_hits = np.unique(hits[:, 1], return_counts=True)
    n_true = int(true_ids.size)
    n_detected = int(hit_true.size)
    con_sum = float(np.sum(1.0 / n_hits)) if n_hits.size else 0.0
    n_pred_hit = int(np.unique(hits[:, 0]).size)

    out: dict[str, float] = {
        "alpha": alpha,
        "n_true": n_true,
        "n_pred": int(pred_all.size),
        "n_detected": n_detected,
        "n_pred_hit": n_pred_hit,
        "cr_det": _ratio(n_detected, n_true),
        "cr_con": _ratio(con_sum, n_detected),
        "cr_con_all": _ratio(con_sum, n_true),
        "cr_pre": _ratio(n_pred_hit, pred_all.size),
    }

    detected = np.isin(true_ids, hit_true)
    out["wide"] = float(wide)
    if true_widths is None:
        out["n_wide"] = 0
        out["cr_det_wide"] = math.nan
    else:
        missing = [int(t) for t in true_ids if int(t) not in true_widths]
        if missing:
            raise BadInputError(None, f"true_widths has no width for crack id(s) {missing[:10]}")
        is_wide = np.array([true_widths[int(t)] >= wide for t in true_ids], dtype=bool)
        out["n_wide"] = int(is_wide.sum())
        out["cr_det_wide"] = _ratio(np.count_nonzero(detected & is_wide), is_wide.sum())

    ids, sizes = np.unique(true_instance[true_instance != 0], return_counts=True)
    is_small = sizes <= small_points
    out["small_points"] = int(small_points)
    out["n_small"] = int(is_small.sum())
    out["cr_det_small"] = _ratio(np.count_nonzero(detected & is_small), is_small.sum())
    return out


def real_crack_hits(
    true_instance: np.ndarray, pred_ids: np.ndarray, alpha: float = 0.5
) -> dict[str, np.ndarray]:
    """Per real crack, how it was found: the crack-wise metrics one crack at a time.

    Args:
        true_instance: Real crack instance per point, (N,); 0 = no crack.
        pred_ids: Predicted crack id per point, (N,); 0 = no crack.
        alpha: Overlap share in (0, 1], as for :func:`crack_metrics`.

    Returns:
        Arrays over the real cracks in increasing id order: ``id``, ``n_points``,
        ``found_points`` (its points in any predicted crack), ``n_hits`` (predicted cracks
        hitting it under the α rule; 0 = missed), ``detected`` (``n_hits > 0``), so that
        ``detected.mean()`` is ``cr_det``, and ``best_hit`` (the hitting predicted crack that
        shares most points with it, the lower id of equals; 0 = missed).
    """
    true_instance, pred_ids, alpha = _checked(true_instance, pred_ids, alpha)
    hits, shared, _, _ = _hits(true_instance, pred_ids, alpha)
    crack = true_instance != 0
    ids, n_points = np.unique(true_instance[crack], return_counts=True)
    found = np.unique(true_instance[crack & (pred_ids != 0)], return_counts=True)
    found_points = np.zeros(ids.size, dtype=np.int64)
    found_points[np.searchsorted(ids, found[0])] = found[1]
    hit_ids, n_hits_of = np.unique(hits[:, 1], return_counts=True)
    n_hits = np.zeros(ids.size, dtype=np.int64)
    n_hits[np.searchsorted(ids, hit_ids)] = n_hits_of
    # The hit sharing most points with each real crack (ties: the lower predicted id).
    order = np.lexsort((hits[:, 0], -shared, hits[:, 1]))
    real, first = np.unique(hits[order, 1], return_index=True)
    best = np.zeros(ids.size, dtype=np.int64)
    best[np.searchsorted(ids, real)] = hits[order, 0][first]
    return {
        "id": ids,
        "n_points": n_points.astype(np.int64),
        "found_points": found_points,
        "n_hits": n_hits,
        "detected": n_hits > 0,
        "best_hit": best,
    }


def _plain(v: Any) -> Any:
    """JSON-safe value: numpy scalars to Python, NaN and inf to None."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def number_text(v: Any) -> str:
    """A metrics table cell: floats to 6 significant digits, NaN as "nan"."""
    v = _plain(v)
    if v is None:
        return "nan"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def write_metrics(
    metrics: Mapping[str, Any],
    out_stem: str | Path,
    formats: Sequence[str] = ("md", "csv", "json"),
    overwrite: bool = False,
) -> list[Path]:
    """Write one metrics dict as a Markdown, CSV and/or JSON table.

    Markdown is a two-column ``metric | value`` table; CSV is one header row of metric names
    and one row of values (so runs can be stacked); JSON is an object, NaN written as null.
    Every target is checked before anything is written.

    Args:
        metrics: Metric name to value (numbers or short strings).
        out_stem: Output path without suffix; ``.md``, ``.csv``, ``.json`` are appended.
        formats: Any of "md", "csv", "json".
        overwrite: Replace existing files instead of raising OutputExistsError.

    Returns:
        The paths written, in the order of ``formats``.
    """
    from pointcrack3d.errors import OutputExistsError

    known = ("md", "csv", "json")
    bad = [f for f in formats if f not in known]
    if bad:
        raise BadInputError(None, f"unknown metrics format(s) {bad}; choose from {list(known)}")
    paths = [Path(f"{out_stem}.{f}") for f in formats]
    if not overwrite:
        for p in paths:
            if p.exists():
                raise OutputExistsError(p)
    names = list(metrics)
    for fmt, path in zip(formats, paths, strict=True):
        with atomic_path(path, overwrite=overwrite) as tmp:
            if fmt == "json":
                data = {k: _plain(v) for k, v in metrics.items()}
                tmp.write_text(json.dumps(data, indent=2) + "\n")
            elif fmt == "csv":
                with open(tmp, "w", newline="") as fh:
                    writer = csv.writer(fh)
                    writer.writerow(names)
                    writer.writerow([number_text(metrics[k]) for k in names])
            else:
                lines = ["| metric | value |", "| --- | --- |"]
                lines += [f"| {k} | {number_text(metrics[k])} |" for k in names]
                tmp.write_text("\n".join(lines) + "\n")
    return paths
