"""Choosing the detection values of a trained model on labelled scans (not in the paper).

The paper fixed Δ_H, Δ_r and Δ_n by hand (Table V). ``calibrate`` runs the network over whole
labelled scans it was not trained on and searches Δ_H (within ±0.08 of the model's own, 0.01
steps), Δ_r, the gap joining's widest gap, Δ_S, Δ_n and Δ_p, then the trace splitting angle.

**Objective.** Let F* be the best point F1 that a single threshold on the probabilities gives on
the scans (0.01 steps). A choice is *admissible* when its point F1 (a point is predicted a crack
point when it lies in a kept crack) is at least F* − ``train.point_f1_slack``: the crack
instances may not cost much more point accuracy than that. Admissible choices are ranked by
the **crack score**, the harmonic mean of cr_det, cr_con and cr_pre (α = 0.5, pooled over the
scans): it is high only when most real cracks are found, each as one instance, and few
instances are false, so that the crack count is near the real one. Choices that are not
admissible rank below, by point F1. Off (0) is tried first for every rule, so a rule is
switched on only where it ranks higher. Trace splitting, tried last with the other values
fixed, must win by more than the noise (the one-standard-error rule of Breiman et al. 1984,
Hastie et al. *The Elements of Statistical Learning* §7.10): its best angle is kept only where
it beats no splitting's crack score by more than one standard error of that score,
sqrt(s (1 - s) / n) for a score s over n real cracks. The result is a
:class:`~pointcrack3d.config.DetectionParams`.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from pointcrack3d.allocator import reuse_freed_memory
from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config, DetectionParams
from pointcrack3d.dataset import with_instances
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.metrics import best_threshold
from pointcrack3d.model.file import ModelBundle

#: Δ_r tried when a model's detection parameters are chosen and ``detect.radius`` is not set:
#: the paper's first, so it wins ties.
CALIBRATION_RADII = (0.04, 0.03, 0.02)
#: Gap joining's widest gap in metres (0 = off, tried first).
CALIBRATION_GAPS = (0.0, 0.1, 0.2)
#: Δ_S - Δ_H tried (0 = no seeded growth, tried first).
CALIBRATION_SEED_STEPS = (0.0, 0.05)
#: Δ_n tried when ``detect.min_points`` is not set: the paper's first, so it wins ties.
CALIBRATION_MIN_POINTS = (20, 10, 5, 50, 100)
#: Trace splitting angles ``calibrate`` tries with the values it chose (0 = off; tried first,
#: and it stays off unless splitting wins by more than one standard error).
CALIBRATION_SPLIT_ANGLES = (0.0, 30.0, 45.0, 60.0)
#: Names of :func:`_table_counts`' counts, in order.
COUNTS = ("n_true", "n_detected", "n_pred", "n_pred_hit", "tp", "con_sum", "n_kept_points")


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
    """The :data:`COUNTS` with clusters of fewer than ``min_points`` points or whose mean
    probability is below ``min_mean_prob`` (> 0) dropped: the counts :func:`crack_metrics`
    and :func:`point_metrics` give on the kept ids (``con_sum``: the sum over detected cracks
    of 1 / the instances hitting each), from one table for every Δ_n at or above the
    clustering's and every Δ_p."""
    kept = table["sizes"] >= max(int(min_points), 1)
    kept[0] = False
    if min_mean_prob > 0:
        kept &= table["means"] >= min_mean_prob
    hit = kept[table["hit_cluster"]]
    _, per_crack = np.unique(table["hit_crack"][hit], return_counts=True)
    return np.array(
        [
            table["n_true"],
            per_crack.size,
            np.count_nonzero(kept),
            np.unique(table["hit_cluster"][hit]).size,
            table["overlap"][kept[table["cluster"]]].sum(),
            (1.0 / per_crack).sum(),
            table["sizes"][kept].sum(),
        ],
        dtype=np.float64,
    )


def _harmonic(*values: float) -> float:
    return len(values) / sum(1.0 / v for v in values) if min(values) > 0 else 0.0


def _scores(counts: np.ndarray, n_crack_points: int) -> dict[str, float]:
    """cr_det, cr_con, cr_pre, the crack score, and point recall and F1 from
    :func:`_table_counts`' counts."""
    c = dict(zip(COUNTS, counts, strict=True))
    det = float(c["n_detected"] / c["n_true"]) if c["n_true"] else 0.0
    con = float(c["con_sum"] / c["n_detected"]) if c["n_detected"] else 0.0
    pre = float(c["n_pred_hit"] / c["n_pred"]) if c["n_pred"] else 0.0
    tp, predicted = float(c["tp"]), float(c["n_kept_points"])
    return {
        "cr_det": det,
        "cr_con": con,
        "cr_pre": pre,
        "crack_score": _harmonic(det, con, pre),
        "recall": tp / n_crack_points if n_crack_points else 0.0,
        "point_f1": 2 * tp / (predicted + n_crack_points) if predicted + n_crack_points else 0.0,
    }


def _key(s: dict[str, float], floor: float) -> tuple:
    """How scores rank (higher is better; module docstring): admissible ones (point F1 at
    least ``floor``) by the crack score, then the others by point F1."""
    if s["point_f1"] >= floor:
        return (1, s["crack_score"], s["point_f1"])
    return (0, s["point_f1"], s["crack_score"])


def score_error(scores: dict[str, float], n_true: int) -> float:
    """The standard error of a crack score over ``n_true`` real cracks, sqrt(s (1 - s) / n)
    (module docstring), 0 without cracks."""
    s = float(scores["crack_score"])
    return float(np.sqrt(s * (1.0 - s) / n_true)) if n_true else 0.0


def _n_cracks(clouds: Sequence[PointCloud]) -> int:
    """The real cracks of clouds with known crack instances."""
    return sum(int(np.unique(c.instance[c.instance > 0]).size) for c in clouds)


def point_f1_floor(clouds: Sequence[PointCloud], probs: Sequence[np.ndarray], slack: float):
    """F* (the best single-threshold point F1 over the clouds, pooled) and F* - ``slack``."""
    truth = np.concatenate([c.instance > 0 for c in clouds])
    best = best_threshold(truth, np.concatenate(probs))[1]
    return best, best - slack


def _candidate_parts(clouds, probs, lowest: float) -> list[tuple]:
    """Per cloud, the (xyz, probs, instance) of the points that can change a score: crack
    points and those at or above the lowest Δ_H tried."""
    parts = []
    for c, p in zip(clouds, probs, strict=True):
        keep = (c.instance > 0) | (p >= lowest)
        parts.append((c.xyz[keep], p[keep], c.instance[keep].astype(np.int64)))
    return parts


class Grid(dict):
    """The values a search tries: ``radii``, ``gaps``, ``seed_steps`` and ``min_points``
    (sequences, tried in that order; the first of equals wins), with the defaults of this
    module for those not given."""

    def __init__(self, **given: Any) -> None:
        super().__init__(
            radii=(0.04,), gaps=(0.0,), seed_steps=CALIBRATION_SEED_STEPS, min_points=(20,)
        )
        unknown = set(given) - set(self)
        if unknown:
            raise ConfigError(f"unknown search values {sorted(unknown)}")
        self.update({k: tuple(np.atleast_1d(v).tolist()) for k, v in given.items()})
        if not self["min_points"] or min(self["min_points"]) < 1:
            raise ConfigError(f"min_points must be integers >= 1, got {given.get('min_points')!r}")


def choose_detection_parameters(
    clouds: Sequence[PointCloud],
    probs: Sequence[np.ndarray],
    base: float,
    grid: Grid | None = None,
    slack: float = 0.05,
) -> tuple[DetectionParams, dict[str, float]]:
    """The Δ_H, Δ_r, gap, Δ_S, Δ_n and Δ_p that rank highest (module docstring).

    Tries every Δ_r, gap and Δ_S = Δ_H + step of ``grid`` (a step of 0: no seeded growth), Δ_H
    within ±0.08 of ``base`` (0.01 steps), every Δ_n of ``grid`` and Δ_p = 0 (off) or Δ_H +
    0.01 ... Δ_H + 0.12, on clouds with known crack instances. Remaining ties go to the
    earlier Δ_r, gap and Δ_S step, then the lower Δ_H, then the earlier Δ_n, then the lower
    Δ_p; where no choice finds a crack, ``base`` with the first of each and no Δ_S or Δ_p.

    Returns:
        The values, and their scores (:func:`_scores`) with ``best_threshold_f1`` (F*).
    """
    from pointcrack3d.cluster import cluster_cracks, mean_probabilities

    grid = grid if grid is not None else Grid()
    best_f1, floor = point_f1_floor(clouds, probs, slack)
    thresholds = [h for h in np.round(np.arange(base - 0.08, base + 0.081, 0.01), 2) if 0 < h < 1]
    parts = _candidate_parts(clouds, probs, min(thresholds, default=1.0))
    n_crack_points = sum(int(np.count_nonzero(c.instance > 0)) for c in clouds)
    sizes = [int(n) for n in grid["min_points"]]
    best_key = (-1,)
    best = DetectionParams(float(base), float(grid["radii"][0]), sizes[0])
    best_scores = _scores(np.zeros(len(COUNTS)), n_crack_points)
    for radius, gap, step, h in itertools.product(
        grid["radii"], grid["gaps"], grid["seed_steps"], thresholds
    ):
        seed = float(round(h + step, 2)) if step > 0 else 0.0
        if seed > 1:  # no point could be a seed: nothing found
            continue
        # Clusters at the smallest Δ_n; a larger one drops the small ones in the table.
        params = DetectionParams(
            float(h), float(radius), min(sizes), seed_threshold=seed, join_gap=float(gap)
        )
        tables = [
            _cluster_table(truth, ids, mean_probabilities(ids, p))
            for xyz, p, truth in parts
            for ids in [cluster_cracks(xyz, p, params)]
        ]
        for n, dp in itertools.product(
            sizes, [0.0, *np.round(h + np.arange(0.01, 0.121, 0.01), 2)]
        ):
            if dp > 1:
                continue
            counts = sum((_table_counts(t, dp, n) for t in tables), np.zeros(len(COUNTS)))
            scores = _scores(counts, n_crack_points)
            key = _key(scores, floor) if counts[2] else (-1,)
            if key > best_key:
                best_key, best_scores = key, scores
                best = replace(params, min_points=n, min_mean_prob=float(dp))
    return best, {**best_scores, "best_threshold_f1": best_f1}


def detection_scores(
    clouds: Sequence[PointCloud], probs: Sequence[np.ndarray], params: DetectionParams
) -> dict[str, float]:
    """The scores of detection values on clouds with known crack instances (α = 0.5, pooled
    over the clouds), as :func:`choose_detection_parameters` scores them."""
    from pointcrack3d.cluster import cluster_cracks, mean_probabilities

    counts = np.zeros(len(COUNTS))
    for c, p in zip(clouds, probs, strict=True):
        ids = cluster_cracks(c.xyz, p, params).astype(np.int64)
        truth = c.instance.astype(np.int64)
        counts += _table_counts(_cluster_table(truth, ids, mean_probabilities(ids, p)), 0.0)
    return _scores(counts, sum(int(np.count_nonzero(c.instance > 0)) for c in clouds))


def _split_choice(
    clouds: Sequence[PointCloud],
    probs: Sequence[np.ndarray],
    params: DetectionParams,
    angles: Sequence[float],
    floor: float,
    n_true: int,
) -> tuple[float, dict[str, dict[str, float]]]:
    """The trace splitting angle among ``angles`` that ranks highest with ``params`` (ties:
    the earlier angle), and every angle's scores keyed by the angle. Where the first angle is
    0 (off), another is kept only when it is admissible and beats off's crack score by more
    than one standard error (module docstring) of its score over the ``n_true`` real cracks."""
    best, best_key, scores = float(angles[0]), None, {}
    for angle in angles:
        s = detection_scores(clouds, probs, replace(params, split_angle=float(angle)))
        scores[f"{float(angle):g}"] = s
        key = _key(s, floor)
        if best_key is None or key > best_key:
            best, best_key = float(angle), key
    off = scores[f"{float(angles[0]):g}"]
    if angles[0] == 0 and best != 0 and _key(off, floor)[0] == 1:
        if scores[f"{best:g}"]["crack_score"] <= off["crack_score"] + score_error(off, n_true):
            best = 0.0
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
    Δ_r, gap and Δ_n where given (else each of :data:`CALIBRATION_RADII`,
    :data:`CALIBRATION_GAPS` and :data:`CALIBRATION_MIN_POINTS`), then the trace splitting
    angle that ranks highest with them (``config.detect.split_angle``, or each of
    :data:`CALIBRATION_SPLIT_ANGLES`). The values are chosen at ``config.detect``'s stride
    and points per tile, which they keep.

    Returns:
        The values, and the calibration record: their scores (every angle's under
        ``split_angles`` where several were tried), F*, the slack, the centre and the number
        of real cracks.
    """
    from pointcrack3d.detect import predict_cloud, resolve_device

    dc = config.detect
    tiles = {"stride": dc.stride, "n_points": dc.n_points, "batch_size": dc.batch_size}
    device = resolve_device(dc.device)
    probs = [predict_cloud(c, bundle, device=device, **tiles) for c in clouds]
    base = _centre(bundle)
    grid = Grid(
        radii=CALIBRATION_RADII if dc.radius is None else dc.radius,
        gaps=CALIBRATION_GAPS if dc.join_gap is None else dc.join_gap,
        min_points=CALIBRATION_MIN_POINTS if dc.min_points is None else dc.min_points,
    )
    slack = config.train.point_f1_slack
    params, scores = choose_detection_parameters(clouds, probs, base, grid, slack)
    if dc.join_angle is not None:
        params = replace(params, join_angle=dc.join_angle)
    floor = scores["best_threshold_f1"] - slack
    n_cracks = _n_cracks(clouds)
    angles = CALIBRATION_SPLIT_ANGLES if dc.split_angle is None else (float(dc.split_angle),)
    if angles != (0.0,):  # off, as asked: nothing more to score
        angle, by_angle = _split_choice(clouds, probs, params, angles, floor, n_cracks)
        params = replace(params, split_angle=angle)
        scores = {**by_angle[f"{angle:g}"], "best_threshold_f1": scores["best_threshold_f1"]}
        if len(angles) > 1:
            scores["split_angles"] = by_angle
    params = replace(params, stride=dc.stride, n_points=dc.n_points)
    record = {**scores, "point_f1_slack": float(slack), "tile_threshold": base}
    record["val_cracks"] = n_cracks
    return params, record


@reuse_freed_memory()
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
