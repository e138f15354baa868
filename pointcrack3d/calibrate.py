"""Choosing the detection values of a trained model on labelled scans (not in the paper).

The paper fixed Δ_H, Δ_r and Δ_n by hand (Table V). ``calibrate`` runs the network over whole
labelled scans it was not trained on and searches Δ_H (within ±0.08 of the model's own, 0.01
steps), Δ_r, Δ_n, Δ_S and Δ_p, then the trace splitting angle, for the most real cracks found
(cr_det, α = 0.5, pooled over the scans) at a crack precision of at least
``train.min_crack_precision`` (then the higher cr_pre); choices that reach none are ranked by
the harmonic mean of the two. Off (0) is tried first for every rule, so a rule is switched on
only where it ranks higher. The result is a :class:`~pointcrack3d.config.DetectionParams`.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config, DetectionParams
from pointcrack3d.dataset import with_instances
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.model.file import ModelBundle

#: Δ_r tried when a model's detection parameters are chosen and ``detect.radius`` is not set:
#: the paper's first, so it wins ties.
CALIBRATION_RADII = (0.04, 0.03, 0.02)
#: Δ_S - Δ_H tried (0 = no seeded growth, tried first).
CALIBRATION_SEED_STEPS = (0.0, 0.05, 0.1, 0.15)
#: Δ_n tried when ``detect.min_points`` is not set: the paper's first, so it wins ties.
CALIBRATION_MIN_POINTS = (20, 15, 10, 5)
#: Trace splitting angles ``calibrate`` tries with the values it chose (0 = off; tried first,
#: so it stays off unless splitting ranks higher).
CALIBRATION_SPLIT_ANGLES = (0.0, 30.0, 45.0, 60.0)


def _cluster_table(truth: np.ndarray, ids: np.ndarray, means: np.ndarray) -> dict[str, Any]:
    """What :func:`_table_counts` needs of one clustering: its (cluster, real crack) overlaps."""
    n_clusters = int(ids.max(initial=0)) + 1
    n_truth = int(truth.max(initial=0)) + 1
    pair, overlap = np.unique(ids * n_truth + truth, return_counts=True)
    cluster, crack = np.divmod(pair, n_truth)
    sizes = np.bincount(ids, minlength=n_clusters)
    real = (cluster > 0) & (crack > 0)
    hit = real & (overlap >= 0.5 * sizes[cluster])  # alpha = 0.5, as crack_metrics
    return {
        "n_true": np.count_nonzero(np.bincount(truth, minlength=n_truth)[1:]),
        "means": means,
        "sizes": sizes,
        "cluster": cluster[real],
        "overlap": overlap[real],
        "hit_cluster": cluster[hit],
        "hit_crack": crack[hit],
    }


def _table_counts(table: dict[str, Any], min_mean_prob: float, min_points: int = 1) -> np.ndarray:
    """n_true, n_detected, n_pred, n_pred_hit and crack points kept, with clusters of fewer
    than ``min_points`` points or whose mean probability is below ``min_mean_prob`` (> 0)
    dropped: the counts :func:`crack_metrics` and :func:`point_metrics` give on the kept ids,
    from one table for every Δ_n at or above the clustering's and every Δ_p."""
    kept = table["sizes"] >= max(int(min_points), 1)
    kept[0] = False
    if min_mean_prob > 0:
        kept &= table["means"] >= min_mean_prob
    hit = kept[table["hit_cluster"]]
    return np.array(
        [
            table["n_true"],
            np.unique(table["hit_crack"][hit]).size,
            np.count_nonzero(kept),
            np.unique(table["hit_cluster"][hit]).size,
            table["overlap"][kept[table["cluster"]]].sum(),
        ],
        dtype=np.float64,
    )


def _rank(
    det: float, pre: float, f1: float, recall: float, min_precision: float, min_recall: float
) -> tuple:
    """How a choice of detection values ranks (higher is better): those reaching
    ``min_precision`` and a point recall of ``min_recall`` by cr_det, then cr_pre; then those
    reaching ``min_precision`` alone, the same way; last those that do not, by crack F1."""
    if pre >= min_precision and det > 0:
        return (2 if recall >= min_recall else 1, det, pre)
    return (0, f1, 0.0)


def _scores(counts: np.ndarray, n_crack_points: int) -> dict[str, float]:
    """cr_det, cr_pre, crack F1 and point recall from :func:`_table_counts`' counts."""
    det = float(counts[1] / counts[0]) if counts[0] else 0.0
    pre = float(counts[3] / counts[2]) if counts[2] else 0.0
    f1 = 2 * det * pre / (det + pre) if det + pre > 0 else 0.0
    recall = float(counts[4] / n_crack_points) if n_crack_points else 0.0
    return {"cr_det": det, "cr_pre": pre, "crack_f1": f1, "recall": recall}


def _key(s: dict[str, float], min_precision: float, min_recall: float) -> tuple:
    return _rank(s["cr_det"], s["cr_pre"], s["crack_f1"], s["recall"], min_precision, min_recall)


def _candidate_parts(clouds, probs, lowest: float) -> list[tuple]:
    """Per cloud, the (xyz, probs, instance) of the points that can change a score: crack
    points and those at or above the lowest Δ_H tried."""
    parts = []
    for c, p in zip(clouds, probs, strict=True):
        keep = (c.instance > 0) | (p >= lowest)
        parts.append((c.xyz[keep], p[keep], c.instance[keep].astype(np.int64)))
    return parts


def choose_detection_parameters(
    clouds: Sequence[PointCloud],
    probs: Sequence[np.ndarray],
    base: float,
    radii: Sequence[float] = (0.04,),
    min_points: int | Sequence[int] = 20,
    min_precision: float = 0.5,
    seed_steps: Sequence[float] = CALIBRATION_SEED_STEPS,
    min_recall: float = 0.0,
) -> tuple[DetectionParams, dict[str, float]]:
    """The Δ_H, Δ_r, Δ_n, Δ_S and Δ_p that find the most cracks at a crack precision of
    ``min_precision``.

    Tries every Δ_r in ``radii``, Δ_S = Δ_H + each of ``seed_steps`` (a step of 0: no seeded
    growth), Δ_H within ±0.08 of ``base`` (0.01 steps), every Δ_n in ``min_points`` (one
    number or several) and Δ_p = 0 (off) or Δ_H + 0.01 ... Δ_H + 0.12, on clouds with known
    crack instances, ranked as the module docstring says (and by point recall reaching
    ``min_recall`` first). Remaining ties go to the earlier Δ_r and Δ_S step as given, then
    the lower Δ_H, then the earlier Δ_n, then the lower Δ_p; where no choice finds a crack,
    ``base`` with the first Δ_r and Δ_n and neither Δ_S nor Δ_p.

    Returns:
        The values, and their ``cr_det``, ``cr_pre``, ``crack_f1`` and point ``recall``.
    """
    from pointcrack3d.cluster import cluster_cracks, mean_probabilities

    thresholds = [h for h in np.round(np.arange(base - 0.08, base + 0.081, 0.01), 2) if 0 < h < 1]
    parts = _candidate_parts(clouds, probs, min(thresholds, default=1.0))
    n_crack_points = sum(int(np.count_nonzero(t > 0)) for _, _, t in parts)
    sizes = [int(min_points)] if np.ndim(min_points) == 0 else [int(n) for n in min_points]
    if not sizes or min(sizes) < 1:
        raise ConfigError(f"min_points must be integers >= 1, got {min_points!r}")
    best_key = (0, 0.0, 0.0)
    best = DetectionParams(float(base), float(radii[0]), sizes[0])
    best_scores = {"cr_det": 0.0, "cr_pre": 0.0, "crack_f1": 0.0, "recall": 0.0}
    for radius, step, h in itertools.product(radii, seed_steps, thresholds):
        seed = float(round(h + step, 2)) if step > 0 else 0.0
        if seed > 1:  # no point could be a seed: nothing found
            continue
        # Clusters at the smallest Δ_n; a larger one drops the small ones in the table.
        params = DetectionParams(float(h), float(radius), min(sizes), seed_threshold=seed)
        tables = [
            _cluster_table(truth, ids, mean_probabilities(ids, p))
            for xyz, p, truth in parts
            for ids in [cluster_cracks(xyz, p, params)]
        ]
        for n, dp in itertools.product(
            sizes, [0.0, *np.round(h + np.arange(0.01, 0.121, 0.01), 2)]
        ):
            counts = sum((_table_counts(t, dp, n) for t in tables), np.zeros(5))
            scores = _scores(counts, n_crack_points)
            key = _key(scores, min_precision, min_recall)
            if key > best_key and dp <= 1:
                best_key, best_scores = key, scores
                best = replace(params, min_points=n, min_mean_prob=float(dp))
    return best, best_scores


def detection_scores(
    clouds: Sequence[PointCloud], probs: Sequence[np.ndarray], params: DetectionParams
) -> dict[str, float]:
    """``cr_det``, ``cr_pre``, ``crack_f1`` and point ``recall`` of detection values on clouds
    with known crack instances (α = 0.5, pooled over the clouds), as
    :func:`choose_detection_parameters` scores them."""
    from pointcrack3d.cluster import cluster_cracks
    from pointcrack3d.metrics import crack_metrics, pool_instances

    pred_all, _ = pool_instances(
        [cluster_cracks(c.xyz, p, params) for c, p in zip(clouds, probs, strict=True)]
    )
    truth_all, _ = pool_instances([cloud.instance for cloud in clouds])
    m = crack_metrics(truth_all, pred_all)
    det, pre = float(np.nan_to_num(m["cr_det"])), float(np.nan_to_num(m["cr_pre"]))
    crack = truth_all > 0
    return {
        "cr_det": det,
        "cr_pre": pre,
        "crack_f1": 2 * det * pre / (det + pre) if det + pre > 0 else 0.0,
        "recall": float(np.count_nonzero(pred_all[crack])) / max(1, int(crack.sum())),
    }


def _split_choice(
    clouds: Sequence[PointCloud],
    probs: Sequence[np.ndarray],
    params: DetectionParams,
    angles: Sequence[float],
    min_precision: float,
    min_recall: float,
) -> tuple[float, dict[str, dict[str, float]]]:
    """The trace splitting angle among ``angles`` that ranks highest with ``params`` (ties:
    the earlier angle), and every angle's scores keyed by the angle."""
    best, best_key, scores = float(angles[0]), None, {}
    for angle in angles:
        s = detection_scores(clouds, probs, replace(params, split_angle=float(angle)))
        scores[f"{float(angle):g}"] = s
        key = _key(s, min_precision, min_recall)
        if best_key is None or key > best_key:
            best, best_key = float(angle), key
    return best, scores


def _centre(bundle: ModelBundle) -> float:
    """The Δ_H the search is centred on: the threshold the network was kept with at training
    (a model calibrated before is calibrated again around the same centre)."""
    meta = bundle.meta
    kept = meta.get("tile_threshold", meta.get("threshold", 0.5))
    return float(meta.get("calibration", {}).get("tile_threshold", kept))


def calibrate_detection(
    bundle: ModelBundle, clouds: Sequence[PointCloud], config: Config
) -> tuple[DetectionParams, dict[str, Any]]:
    """The detection values of a trained model, chosen on labelled scans.

    Runs the network over each cloud (crack instances known) and keeps the
    :func:`choose_detection_parameters` around the model's threshold, with ``config.detect``'s
    Δ_r and Δ_n where given (else each of :data:`CALIBRATION_RADII` and
    :data:`CALIBRATION_MIN_POINTS`), then the trace splitting angle that ranks highest with
    them (``config.detect.split_angle``, or each of :data:`CALIBRATION_SPLIT_ANGLES`). The
    values are chosen at ``config.detect``'s stride and points per tile, which they keep.

    Returns:
        The values, and the calibration record: their scores (every angle's under
        ``split_angles`` where several were tried), the centre, the number of real cracks and
        the crack precision and point recall asked for.
    """
    from pointcrack3d.detect import predict_cloud, resolve_device

    dc = config.detect
    tiles = {"stride": dc.stride, "n_points": dc.n_points, "batch_size": dc.batch_size}
    device = resolve_device(dc.device)
    probs = [predict_cloud(c, bundle, device=device, **tiles) for c in clouds]
    base = _centre(bundle)
    radii = CALIBRATION_RADII if dc.radius is None else (dc.radius,)
    sizes = CALIBRATION_MIN_POINTS if dc.min_points is None else (dc.min_points,)
    min_precision, min_recall = config.train.min_crack_precision, config.train.min_point_recall
    params, scores = choose_detection_parameters(
        clouds, probs, base, radii, sizes, min_precision, min_recall=min_recall
    )
    angles = CALIBRATION_SPLIT_ANGLES if dc.split_angle is None else (float(dc.split_angle),)
    if angles != (0.0,):  # off, as asked: nothing more to score
        angle, by_angle = _split_choice(clouds, probs, params, angles, min_precision, min_recall)
        params = replace(params, split_angle=angle)
        scores = dict(by_angle[f"{angle:g}"])
        if len(angles) > 1:
            scores["split_angles"] = by_angle
    params = replace(params, stride=dc.stride, n_points=dc.n_points)
    n_cracks = int(sum(np.unique(c.instance[c.instance > 0]).size for c in clouds))
    record = {
        **scores,
        "tile_threshold": base,
        "val_cracks": n_cracks,
        "min_crack_precision": float(min_precision),
        "min_point_recall": float(min_recall),
    }
    return params, record


def calibrate_model(
    bundle: ModelBundle, clouds: Sequence[PointCloud], config: Config
) -> ModelBundle:
    """A copy of a trained model whose detection values are chosen on labelled scans.

    :func:`calibrate_detection` on ``clouds`` (whole scans the model was not trained on, e.g.
    a user's own labelled scans of their scanner and rock); the crack instances come from
    each cloud's ``instance`` or, when it has none, from its labels. The values are chosen at
    ``config.detect``'s stride and points per tile or, where those are None, at the ones the
    model's values were chosen at before (as detect would tile), so calibrating a calibrated
    model again keeps its tiling. The network is unchanged (its shape descriptors computed at
    ``config.detect.descriptor_spacing``, when given); ``meta["calibration"]`` holds the
    scores and ``meta["calibrated_on"]`` names the scans.

    Raises:
        BadInputError: A cloud has no crack labels.
    """
    from pointcrack3d.detect import with_descriptor_spacing

    parts = []
    for cloud in clouds:
        if cloud.labels is None:
            raise BadInputError(
                cloud.meta.get("path"),
                "calibration needs crack labels (a label field or --labels-file)",
            )
        parts.append(with_instances(cloud))
    bundle = with_descriptor_spacing(bundle, config.detect.descriptor_spacing)
    old = bundle.detection or DetectionParams()
    tiling = {
        k: getattr(old, k) for k in ("stride", "n_points") if getattr(config.detect, k) is None
    }
    config = replace(config, detect=replace(config.detect, **tiling))
    params, record = calibrate_detection(bundle, parts, config)
    meta = {**bundle.meta, "calibration": record}
    meta["calibrated_on"] = [str(c.meta.get("path", "<memory>")) for c in clouds]
    return replace(bundle, detection=params, meta=meta)
