"""Training on labelled scans (paper §IV): crack-centred tiles, focal loss, Adam, step decay.

The run folder holds ``model.safetensors`` (the epoch with the best validation F1 at its own
threshold, with the detection parameters Δ_H, Δ_r, Δ_n, Δ_S and Δ_p of
:func:`calibrate_detection` recorded in it when training completes), ``last.safetensors``,
``last.ckpt`` (everything ``--resume`` needs), ``log.csv``, TensorBoard events under ``tb/``
and the resolved ``config.yaml``. Every random choice of epoch ``e`` is drawn from generators
seeded with ``(seed, e)``, so a resumed run continues exactly as an uninterrupted one would.
"""

from __future__ import annotations

import csv
import itertools
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import MAX_CRACK_WEIGHT, Config, config_to_dict, save_config
from pointcrack3d.errors import BadInputError, ConfigError, PointCrackError
from pointcrack3d.model_file import ModelBundle, save_model

LOG_COLUMNS = (
    "epoch",
    "lr",
    "train_loss",
    "val_loss",
    "val_precision",
    "val_recall",
    "val_f1",
    "val_threshold",
    "val_best_f1",
    "seconds",
)


@dataclass
class TileSet:
    """Network inputs of many tiles, stacked.

    Attributes:
        coords: (T, n, 3) float32 tile coordinates in [0, 1].
        feats: (T, n, C) float32 normalised features (C may be 0).
        labels: (T, n) float32, 1 = crack.
        weights: (T, n) float32 loss weights (:func:`crack_weights`), or None: all 1.
    """

    coords: np.ndarray
    feats: np.ndarray
    labels: np.ndarray
    weights: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.coords.shape[0])


def crack_instances(cloud: PointCloud, radius: float = 0.05) -> np.ndarray:
    """Per-point crack instance ids: the cloud's own, else clusters of its crack labels."""
    if cloud.labels is None:
        raise BadInputError(cloud.meta.get("path"), "training needs per-point crack labels")
    if cloud.instance is not None:
        return np.where(cloud.labels > 0, cloud.instance, 0).astype(np.int32)
    from pointcrack3d.cluster import euclidean_clusters

    out = np.zeros(len(cloud), dtype=np.int32)
    crack = np.flatnonzero(cloud.labels > 0)
    if crack.size:
        out[crack] = euclidean_clusters(cloud.xyz[crack], radius) + 1
    return out


def with_instances(cloud: PointCloud) -> PointCloud:
    """The cloud with its crack instances (:func:`crack_instances`), computed only if missing."""
    if cloud.instance is not None:
        return cloud
    return replace(cloud, instance=crack_instances(cloud))


def crack_weights(instances: Sequence[np.ndarray], balance: float) -> list[np.ndarray]:
    """Per-point loss weights (``train.crack_balance``) of scans with crack instance ids.

    A point of a crack of n points weighs (n_median / n)^balance, clipped to
    [1, MAX_CRACK_WEIGHT], with n_median the median size of all the scans' cracks (instance
    ids are per scan): cracks smaller than the median count for more, the others as they are
    (point recall is mostly theirs). Surface points weigh 1; ``balance`` = 0 gives all 1.
    ``instances``: per scan, 0 = surface.
    """
    if not (np.isfinite(balance) and balance >= 0):
        raise ConfigError(f"train.crack_balance must be a number >= 0, got {balance!r}")
    # per scan: which crack each crack point is in (0..k-1) and the k cracks' sizes
    cracks = [
        np.unique(inst[inst > 0], return_inverse=True, return_counts=True)[1:] for inst in instances
    ]
    sizes = np.concatenate([counts for _, counts in cracks]) if cracks else np.zeros(0)
    n_median = float(np.median(sizes)) if sizes.size else 0.0
    out = []
    for inst, (which, counts) in zip(instances, cracks, strict=True):
        w = np.ones(len(inst), np.float32)
        if counts.size:
            per_crack = np.clip((n_median / counts) ** balance, 1.0, MAX_CRACK_WEIGHT)
            w[inst > 0] = per_crack[which.reshape(-1)]
        out.append(w)
    return out


def split_training_points(
    cloud: PointCloud, config: Config, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the training and validation points of one labelled scan (paper §IV-A).

    Cracks are split by instance (``val_fraction`` to validation); each part keeps its cracks'
    points and the surface within ``edge_distance`` of them. ``negatives`` adds that share of
    the remaining surface, in blocks of one tile side, as hard negatives (0 = the paper's
    crack-centred set only); ``val_fraction`` of those blocks go to validation, so that its
    F1, which picks the best model and Δ_H, counts the false positives a whole scan gives.
    """
    from pointcrack3d.synthetic import crack_centred

    tc = config.train
    inst = crack_instances(cloud)
    ids = np.unique(inst[inst > 0])
    if ids.size == 0:
        raise BadInputError(cloud.meta.get("path"), "the scan has no crack points to train on")
    ids = rng.permutation(ids)
    n_val = int(round(ids.size * tc.val_fraction)) if ids.size > 1 else 0
    val_ids, train_ids = ids[:n_val], ids[n_val:]
    labelled = cloud.subset(slice(None))
    labelled.instance = inst
    train_idx = crack_centred(labelled, train_ids, tc.edge_distance)
    val_idx = crack_centred(labelled, val_ids, tc.edge_distance) if n_val else np.zeros(0, np.int64)
    val_idx = np.setdiff1d(val_idx, train_idx)
    if tc.negatives > 0:
        # Hard negatives come as whole blocks of surface (one tile side wide), so that they
        # keep the point density a scan has, never as scattered single points.
        rest = np.setdiff1d(np.arange(len(cloud)), np.union1d(train_idx, val_idx))
        blocks = np.floor((cloud.xyz[rest] - cloud.xyz.min(axis=0)) / config.tile.size)
        _, block_of = np.unique(blocks.astype(np.int64), axis=0, return_inverse=True)
        draw = rng.random((2, int(block_of.max()) + 1 if block_of.size else 0))
        chosen = draw[0] < tc.negatives
        to_val = chosen & (draw[1] < tc.val_fraction) if n_val else np.zeros_like(chosen)
        block_of = block_of.reshape(-1)
        train_idx = np.union1d(train_idx, rest[(chosen & ~to_val)[block_of]])
        val_idx = np.union1d(val_idx, rest[to_val[block_of]])
    return np.sort(train_idx), np.sort(val_idx)


def build_tiles(
    clouds: Sequence[PointCloud],
    config: Config,
    normalizer,
    *,
    copies: int,
    seed: int,
    raw_features: Sequence[np.ndarray] | None = None,
    point_weights: Sequence[np.ndarray] | None = None,
) -> TileSet:
    """Tiles of every cloud, each cloud shifted by ``copies`` random offsets (paper §IV-A).

    Args:
        raw_features: Per cloud, its (N, C) raw features; by default taken from the cloud
            itself (pass them for a part of a scan: its "local" features come from the scan).
        point_weights: Per cloud, its (N,) loss weights; None = all 1 (``TileSet.weights``
            None).
    """
    from pointcrack3d.tiling import (
        FEATURE_COLUMNS,
        augment_offsets,
        cloud_features,
        iter_tiles,
        tile_coordinates,
    )

    features = config.model.features
    coords, feats, labels, weights = [], [], [], []
    for ci, cloud in enumerate(clouds):
        rng = np.random.default_rng([seed, ci])
        offsets = augment_offsets(rng, copies) if copies > 0 else np.zeros((1, 3))
        raw = None
        if features and raw_features is not None:
            raw = raw_features[ci]
        elif features:
            raw = cloud_features(cloud, features, config.tile.descriptor_spacing)
        for k, offset in enumerate(offsets):
            xyz = cloud.xyz + offset
            for tile in iter_tiles(
                xyz, config.tile, rng=np.random.default_rng([seed, ci, k]), for_training=True
            ):
                coords.append(tile_coordinates(xyz, tile, config.tile.size))
                lab = cloud.labels[tile.sample] > 0
                labels.append(lab.astype(np.float32))
                if point_weights is not None:
                    weights.append(point_weights[ci][tile.sample].astype(np.float32))
                if raw is not None:
                    feats.append(normalizer.transform(raw[tile.sample]).astype(np.float32))
    n = config.tile.n_points
    c = sum(FEATURE_COLUMNS[f] for f in features)
    return TileSet(
        coords=np.stack(coords) if coords else np.zeros((0, n, 3), np.float32),
        feats=np.stack(feats) if feats else np.zeros((len(coords), n, c), np.float32),
        labels=np.stack(labels) if labels else np.zeros((0, n), np.float32),
        weights=(np.stack(weights) if weights else np.zeros((0, n), np.float32))
        if point_weights is not None
        else None,
    )


def _loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    config: Config,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean loss over the points, each point's loss times its ``weight`` when given."""
    from pointcrack3d.losses import binary_cross_entropy, focal_loss

    tc = config.train
    reduction = "mean" if weight is None else "none"
    if tc.loss == "focal":
        loss = focal_loss(logits, target, gamma=tc.gamma, alpha=tc.alpha, reduction=reduction)
    elif tc.loss == "bce":
        loss = binary_cross_entropy(logits, target, reduction=reduction)
    else:
        raise PointCrackError(f"train.loss {tc.loss!r}: expected 'focal' or 'bce'")
    return loss if weight is None else (loss * weight).mean()


def _predict_tiles(model, tiles: TileSet, config: Config, device) -> tuple[np.ndarray, float]:
    """Sample probabilities (T, n) of the tiles and their mean loss."""
    model.eval()
    losses, probs = [], []
    bs = max(1, config.train.batch_size)
    with torch.inference_mode():
        for i in range(0, len(tiles), bs):
            x = torch.from_numpy(tiles.coords[i : i + bs]).to(device)
            f = None
            if tiles.feats.shape[2]:
                f = torch.from_numpy(tiles.feats[i : i + bs]).to(device)
            y = torch.from_numpy(tiles.labels[i : i + bs]).to(device)
            logits = model(x, f)
            losses.append(float(_loss(logits, y, config)) * x.shape[0])
            probs.append(torch.sigmoid(logits).float().cpu().numpy())
    return np.concatenate(probs), sum(losses) / len(tiles)


def _evaluate(model, tiles: TileSet, config: Config, device) -> dict[str, float]:
    from pointcrack3d.metrics import point_metrics

    if len(tiles) == 0:
        nan = math.nan
        return {"val_loss": nan, "precision": nan, "recall": nan, "f1": nan, "threshold": nan,
                "best_f1": nan}  # fmt: skip
    probs, loss = _predict_tiles(model, tiles, config, device)
    m = point_metrics(tiles.labels.reshape(-1) > 0, probs.reshape(-1) >= 0.5)
    threshold, best_f1 = best_threshold(tiles.labels, probs)
    return {
        "val_loss": loss,
        "precision": m["precision"],
        "recall": m["recall"],
        "f1": m["f1"],
        "threshold": threshold,
        "best_f1": best_f1,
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
#: Core splitting steps ``calibrate`` tries with each angle (0 = off; tried first). Finer steps
#: split more cracks into more pieces; on the default model's calibration scans they found no
#: more cracks than 0.1.
CALIBRATION_CORE_STEPS = (0.0, 0.1)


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


def choose_detection_parameters(
    clouds: Sequence[PointCloud],
    probs: Sequence[np.ndarray],
    base: float,
    radii: Sequence[float] = (0.04,),
    min_points: int | Sequence[int] = 20,
    min_precision: float = 0.5,
    seed_steps: Sequence[float] = CALIBRATION_SEED_STEPS,
    min_recall: float = 0.0,
) -> dict[str, Any]:
    """The Δ_H, Δ_r, Δ_n, Δ_S and Δ_p that find the most cracks at a crack precision of
    ``min_precision``.

    Tries every Δ_r in ``radii``, Δ_S = Δ_H + each of ``seed_steps`` (a step of 0: no seeded
    growth), Δ_H within ±0.08 of ``base`` (0.01 steps), every Δ_n in ``min_points`` (one
    number or several) and Δ_p = 0 (off) or Δ_H + 0.01 ... Δ_H + 0.12, on clouds with known
    crack instances (α = 0.5, pooled over the clouds). Among the choices whose ``cr_pre``
    reaches ``min_precision`` it keeps the highest ``cr_det`` (then the higher ``cr_pre``),
    among those whose point recall reaches ``min_recall`` too where there are any; when none
    reaches ``min_precision``, the best harmonic mean of the two. Remaining ties go to the
    earlier Δ_r and Δ_S step as given, then the lower Δ_H, then the earlier Δ_n as given, then
    the lower Δ_p; where no choice finds a crack, ``base`` with the first Δ_r and Δ_n and
    neither Δ_S nor Δ_p.

    Returns:
        ``threshold``, ``radius``, ``min_points``, ``seed_threshold`` (0 = off),
        ``min_mean_prob`` (0 = off) and ``scores``: ``cr_det``, ``cr_pre``, ``crack_f1`` and
        the point ``recall``.
    """
    from pointcrack3d.cluster import cluster_cracks, mean_probabilities

    thresholds = [h for h in np.round(np.arange(base - 0.08, base + 0.081, 0.01), 2) if 0 < h < 1]
    # Points that are neither crack points nor above any Δ_H tried change no score: drop them.
    lowest = min(thresholds, default=1.0)
    parts = []
    for c, p in zip(clouds, probs, strict=True):
        keep = (c.instance > 0) | (p >= lowest)
        parts.append((c.xyz[keep], p[keep], c.instance[keep].astype(np.int64)))
    n_crack_points = sum(int(np.count_nonzero(t > 0)) for _, _, t in parts)
    sizes = [int(min_points)] if np.ndim(min_points) == 0 else [int(n) for n in min_points]
    if not sizes or min(sizes) < 1:
        raise ConfigError(f"min_points must be integers >= 1, got {min_points!r}")

    best_key = (0, 0.0, 0.0)
    best = {
        "threshold": float(base),
        "radius": float(radii[0]),
        "min_points": sizes[0],
        "seed_threshold": 0.0,
        "min_mean_prob": 0.0,
        "scores": {"cr_det": 0.0, "cr_pre": 0.0, "crack_f1": 0.0, "recall": 0.0},
    }
    for radius in radii:
        for step in seed_steps:
            for h in thresholds:
                seed = float(round(h + step, 2)) if step > 0 else 0.0
                # Clusters at the smallest Δ_n; a larger one drops the small ones in the table.
                ids = [
                    cluster_cracks(xyz, p, h, radius, min(sizes), seed_threshold=seed)
                    for xyz, p, _ in parts
                ]
                tables = [
                    _cluster_table(truth, i, mean_probabilities(i, p))
                    for (_, p, truth), i in zip(parts, ids, strict=True)
                ]
                for n, dp in itertools.product(
                    sizes, [0.0, *np.round(h + np.arange(0.01, 0.121, 0.01), 2)]
                ):
                    counts = sum((_table_counts(t, dp, n) for t in tables), np.zeros(5))
                    det = counts[1] / counts[0] if counts[0] else 0.0
                    pre = counts[3] / counts[2] if counts[2] else 0.0
                    f1 = 2 * det * pre / (det + pre) if det + pre > 0 else 0.0
                    recall = float(counts[4] / n_crack_points) if n_crack_points else 0.0
                    key = _rank(det, pre, f1, recall, min_precision, min_recall)
                    if key > best_key:
                        best_key = key
                        det, pre, f1 = float(det), float(pre), float(f1)
                        best = {
                            "threshold": float(h),
                            "radius": float(radius),
                            "min_points": n,
                            "seed_threshold": seed,
                            "min_mean_prob": float(dp),
                            "scores": {
                                "cr_det": det,
                                "cr_pre": pre,
                                "crack_f1": f1,
                                "recall": recall,
                            },  # fmt: skip
                        }
    return best


#: Exponent β of the point refiner's per-crack weights (see :func:`crack_weights`).
REFINE_CRACK_BALANCE = 0.5
#: ``train.refine``: no point refiner; fit one and keep it if it finds more cracks (or as many
#: more precisely); fit one and keep it.
REFINE_MODES = ("off", "try", "keep")


def refine_mode(config: Config) -> str:
    """``config.train.refine``, checked (YAML reads an unquoted off / no as false and on / yes
    as true: they stand for off and try)."""
    mode = {"False": "off", "True": "try"}.get(str(config.train.refine), config.train.refine)
    if mode not in REFINE_MODES:
        raise ConfigError(f"train.refine must be one of {', '.join(REFINE_MODES)}, got {mode!r}")
    return mode


def _refined_choice(
    bundle: ModelBundle,
    clouds: Sequence[PointCloud],
    probs: Sequence[np.ndarray],
    radii: Sequence[float],
    sizes: Sequence[int],
    config: Config,
) -> dict[str, Any] | None:
    """A point refiner fitted on the clouds and the detection values chosen on its
    cross-fitted probabilities (:func:`pointcrack3d.refine.cross_fitted`); None where it
    cannot be fitted (fewer than two clouds, no crack or no surface point to learn from)."""
    from pointcrack3d.refine import REFINE_FLOOR, candidates, cross_fitted, refine_features
    from pointcrack3d.tiling import CloudFeatures

    # Small cracks count for more, as in the default model's loss: crack_balance 0.5, whatever
    # train.crack_balance the network was trained with.
    point_weights = crack_weights([c.instance for c in clouds], REFINE_CRACK_BALANCE)
    index, rows, truth, weights = [], [], [], []
    for cloud, p, w in zip(clouds, probs, point_weights, strict=True):
        idx = candidates(p, REFINE_FLOOR)
        feats = None
        if bundle.features:
            feats = CloudFeatures(cloud, bundle.features, bundle.tile.descriptor_spacing)
        index.append(idx)
        rows.append(refine_features(cloud.xyz, p, feats, idx))
        truth.append(cloud.instance[idx] > 0)
        weights.append(w[idx])
    fitted = cross_fitted(rows, truth, weights, seed=config.train.seed)
    if fitted is None:
        return None
    refiner, scored = fitted
    refined = []
    for p, idx, q in zip(probs, index, scored, strict=True):
        p = np.asarray(p, dtype=np.float32).copy()
        p[idx] = refiner.combine(p[idx], q)
        refined.append(p)
    every = np.concatenate([c.instance > 0 for c in clouds])
    centre, _ = best_threshold(every, np.concatenate(refined))
    # Δ_H is searched within 0.08 of the centre: not below the floor, where points are
    # the network's alone.
    centre = max(centre, round(REFINE_FLOOR + 0.08, 2))
    chosen = choose_detection_parameters(
        clouds,
        refined,
        centre,
        radii,
        sizes,
        config.train.min_crack_precision,
        min_recall=config.train.min_point_recall,
    )
    return {"refiner": refiner, "chosen": chosen, "probs": refined}


def detection_scores(
    clouds: Sequence[PointCloud],
    probs: Sequence[np.ndarray],
    values: dict[str, Any],
    split_angle: float = 0.0,
    core_step: float = 0.0,
) -> dict[str, float]:
    """``cr_det``, ``cr_pre``, ``crack_f1`` and point ``recall`` of detection values on clouds
    with known crack instances (α = 0.5, pooled over the clouds), as
    :func:`choose_detection_parameters` scores them, with trace splitting at ``split_angle``
    and core splitting at ``core_step``."""
    from pointcrack3d.cluster import cluster_cracks
    from pointcrack3d.metrics import crack_metrics, pool_instances

    pred_all, _ = pool_instances(
        [
            cluster_cracks(
                cloud.xyz,
                p,
                values["threshold"],
                values["radius"],
                values["min_points"],
                min_mean_prob=values["min_mean_prob"],
                seed_threshold=values["seed_threshold"],
                split_angle=split_angle,
                core_step=core_step,
            )
            for cloud, p in zip(clouds, probs, strict=True)
        ]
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


def _split_key(angle: float, step: float) -> str:
    """Key of a (split angle, core step) pair's scores: the angle, then ``/core STEP`` where
    the step is not 0."""
    return f"{float(angle):g}" + (f"/core {float(step):g}" if step else "")


def _split_choice(
    clouds: Sequence[PointCloud],
    probs: Sequence[np.ndarray],
    values: dict[str, Any],
    angles: Sequence[float],
    min_precision: float,
    min_recall: float,
    steps: Sequence[float] = (0.0,),
) -> tuple[float, float, dict[str, dict[str, float]]]:
    """The trace splitting angle among ``angles`` and core step among ``steps`` that rank
    highest with the chosen values (ties: the earlier step, then the earlier angle), and every
    pair's scores keyed by its angle (with ``/core STEP`` after it where the step is not 0)."""
    best, best_key, scores = (float(angles[0]), float(steps[0])), None, {}
    for step in steps:
        for angle in angles:
            s = detection_scores(clouds, probs, values, float(angle), float(step))
            scores[_split_key(angle, step)] = s
            key = _rank(
                s["cr_det"], s["cr_pre"], s["crack_f1"], s["recall"], min_precision, min_recall
            )
            if best_key is None or key > best_key:
                best, best_key = (float(angle), float(step)), key
    return best[0], best[1], scores


def calibrate_detection(
    bundle: ModelBundle, clouds: Sequence[PointCloud], config: Config
) -> dict[str, Any]:
    """Δ_H, Δ_r, Δ_n, Δ_S and Δ_p of a trained model, chosen on validation scans (not in the
    paper).

    Runs detection's network over each cloud (labels and crack instances known) and keeps the
    :func:`choose_detection_parameters` around the model's threshold, with ``config.detect``'s
    Δ_r and Δ_n (where None, each of :data:`CALIBRATION_RADII` and
    :data:`CALIBRATION_MIN_POINTS`), ``config.train.min_crack_precision`` and
    ``min_point_recall``: what matters is cracks found, with few false ones, which the point
    F1 that chose the model's threshold weighs neither. With those values it then keeps the
    trace splitting angle and core splitting step that rank highest
    (``config.detect.split_angle``, or each of :data:`CALIBRATION_SPLIT_ANGLES`, with
    ``config.detect.core_step``, or each of :data:`CALIBRATION_CORE_STEPS`; off first, so it
    wins ties).

    Returns:
        ``threshold``, ``radius``, ``min_points``, ``seed_threshold``, ``min_mean_prob``,
        ``split_angle``, ``core_step``, ``calibration`` (its scores, with every pair's under
        ``split_angles`` where several were tried, and the crack precision and point recall
        asked for; ``refiner``: off, kept, not kept or not fitted, with the other choice's
        scores under ``without_refiner`` or ``with_refiner``), and ``refiner``
        (a :class:`~pointcrack3d.refine.PointRefiner`) where ``train.refine`` kept one.
    """
    from pointcrack3d.predict import predict_cloud, resolve_device

    mode = refine_mode(config)
    dc = config.detect
    device = resolve_device(dc.device)
    tiles = {"stride": dc.stride, "n_points": dc.n_points, "batch_size": dc.batch_size}
    probs = [predict_cloud(c, bundle, device=device, refine=False, **tiles) for c in clouds]
    # The threshold the model was kept with: a model calibrated before (a resumed run whose
    # best epoch did not change) is calibrated again around the same centre.
    kept = bundle.meta.get("threshold", 0.5)
    base = float(bundle.meta.get("calibration", {}).get("tile_threshold", kept))
    radii = CALIBRATION_RADII if dc.radius is None else (dc.radius,)
    sizes = CALIBRATION_MIN_POINTS if dc.min_points is None else (dc.min_points,)
    min_precision, min_recall = config.train.min_crack_precision, config.train.min_point_recall
    chosen = choose_detection_parameters(
        clouds, probs, base, radii, sizes, min_precision, min_recall=min_recall
    )
    scores = chosen.pop("scores")
    refined, verdict = None, "off"
    if mode != "off":
        refined = _refined_choice(bundle, clouds, probs, radii, sizes, config)
        verdict = "not fitted (it needs two or more scans with crack and surface points)"
    if refined is not None:
        other = refined["chosen"]
        other_scores = other.pop("scores")
        ranks = [
            _rank(s["cr_det"], s["cr_pre"], s["crack_f1"], s["recall"], min_precision, min_recall)
            for s in (other_scores, scores)
        ]
        better = ranks[0] > ranks[1]
        if mode == "keep" or better:
            chosen = {**other, "refiner": refined["refiner"]}
            scores, verdict = {**other_scores, "without_refiner": scores}, "kept"
            probs = refined["probs"]
        else:
            scores, verdict = {**scores, "with_refiner": other_scores}, "not kept"
    scores["refiner"] = verdict
    angles = CALIBRATION_SPLIT_ANGLES if dc.split_angle is None else (float(dc.split_angle),)
    steps = CALIBRATION_CORE_STEPS if dc.core_step is None else (float(dc.core_step),)
    angle, step, by_angle = 0.0, 0.0, {}
    if angles != (0.0,) or steps != (0.0,):  # both off, as asked: nothing to score
        angle, step, by_angle = _split_choice(
            clouds, probs, chosen, angles, min_precision, min_recall, steps
        )
    chosen["split_angle"] = angle
    chosen["core_step"] = step
    if angle or step:  # the scores split at the chosen angle and step
        chosen_scores = by_angle[_split_key(angle, step)]
        scores.update({k: chosen_scores[k] for k in ("cr_det", "cr_pre", "crack_f1", "recall")})
    if len(angles) * len(steps) > 1:  # and every pair's beside them
        scores["split_angles"] = by_angle
    n_cracks = int(sum(np.unique(c.instance[c.instance > 0]).size for c in clouds))
    # Detection then tiles as the values were chosen.
    if dc.stride is not None:
        chosen["stride"] = float(dc.stride)
    if dc.n_points is not None:
        chosen["n_points"] = int(dc.n_points)
    return {
        **chosen,
        "calibration": {
            **scores,
            "tile_threshold": base,
            "val_cracks": n_cracks,
            "min_crack_precision": float(min_precision),
            "min_point_recall": float(min_recall),
        },
    }


def calibrate_model(
    bundle: ModelBundle, clouds: Sequence[PointCloud], config: Config
) -> ModelBundle:
    """A copy of a trained model whose detection parameters are chosen on labelled scans.

    :func:`calibrate_detection` on ``clouds`` (whole scans the model was not trained on, e.g.
    a user's own labelled scans of their scanner and rock); the crack instances come from
    each cloud's ``instance`` or, when it has none, from its labels (:func:`crack_instances`).
    The values are chosen at ``config.detect``'s stride and points per tile or, where those
    are None, at the ones the model's values were chosen at before (as detect would tile; none
    recorded: its training tiles'), so calibrating a calibrated model again keeps its tiling.
    The network and its tiling are unchanged (but for ``config.detect.descriptor_spacing``,
    when given: the copy computes its shape descriptors at it); the new values replace the
    model's and ``meta["calibrated_on"]`` names the scans. The copy has a point refiner only
    where this calibration kept one (``config.train.refine``), as its values were chosen so.

    Raises:
        BadInputError: A cloud has no crack labels.
    """
    refine_mode(config)  # a bad value is an error before any work
    parts = []
    for cloud in clouds:
        if cloud.labels is None:
            raise BadInputError(
                cloud.meta.get("path"),
                "calibration needs crack labels (a label field or --labels-file)",
            )
        parts.append(with_instances(cloud))
    from pointcrack3d.predict import recorded_tiling, with_descriptor_spacing

    bundle = with_descriptor_spacing(bundle, config.detect.descriptor_spacing)
    tiling = {k: v for k, v in recorded_tiling(bundle).items() if getattr(config.detect, k) is None}
    config = replace(config, detect=replace(config.detect, **tiling))
    chosen = calibrate_detection(bundle, parts, config)
    refiner = chosen.pop("refiner", None)
    meta = {**bundle.meta, **chosen}  # the recorded tiling, if any, is in ``chosen`` again
    meta["calibrated_on"] = [str(c.meta.get("path", "<memory>")) for c in clouds]
    return replace(bundle, meta=meta, refiner=refiner)


def split_scans(
    clouds: Sequence[PointCloud], config: Config
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per scan, the indices of its training and validation points (a pure function of the
    seed; see :func:`split_training_points`)."""
    split_rng = np.random.default_rng([config.train.seed, 7])
    return [split_training_points(cloud, config, split_rng) for cloud in clouds]


def validation_clouds(
    clouds: Sequence[PointCloud], config: Config, splits: Sequence | None = None
) -> list[PointCloud]:
    """The validation parts of the scans, each with its crack instances."""
    parts = []
    for cloud, (_, va) in zip(clouds, splits or split_scans(clouds, config), strict=True):
        if va.size:
            part = cloud.subset(va)
            part.instance = crack_instances(cloud)[va]
            parts.append(part)
    return parts


def prepare_data(clouds: Sequence[PointCloud], config: Config, normalizer=None):
    """Training and validation tiles and the feature normaliser (a pure function of the seed).

    Args:
        normalizer: The :class:`~pointcrack3d.tiling.FeatureNormalizer` to scale features
            with (a model's own, to fine-tune it); by default fitted on the training parts.

    Returns:
        (train_tiles, val_tiles, normalizer or None, val_clouds): the last are the validation
        parts of the scans (:func:`validation_clouds`), for :func:`calibrate_detection`.
    """
    from pointcrack3d.tiling import FeatureNormalizer, cloud_features

    tc = config.train
    features = config.model.features
    # Instances once per scan: the split, the validation parts and the weights all use them.
    clouds = [with_instances(c) for c in clouds]
    splits = split_scans(clouds, config)
    weights = None
    if tc.crack_balance:
        weights = crack_weights([crack_instances(c) for c in clouds], tc.crack_balance)
    train_parts, train_raw, val_raw, train_weights = [], [], [], []
    for ci, (cloud, (tr, va)) in enumerate(zip(clouds, splits, strict=True)):
        # Features of the whole scan, then cut: a part's shape descriptors near its edge must
        # be those of the scan, as they are at detection.
        raw = np.zeros((len(cloud), 0))
        if features:
            raw = cloud_features(cloud, features, config.tile.descriptor_spacing)
        train_parts.append(cloud.subset(tr))
        train_raw.append(raw[tr])
        if weights is not None:
            train_weights.append(weights[ci][tr])
        if va.size:
            val_raw.append(raw[va])
    val_parts = validation_clouds(clouds, config, splits)
    if not features:
        normalizer = None
    elif normalizer is None:
        normalizer = FeatureNormalizer.fit(np.concatenate(train_raw))
    train_tiles = build_tiles(
        train_parts,
        config,
        normalizer,
        copies=tc.augment_copies,
        seed=tc.seed,
        raw_features=train_raw,
        point_weights=train_weights if weights is not None else None,
    )
    val_tiles = build_tiles(
        val_parts, config, normalizer, copies=0, seed=tc.seed + 1, raw_features=val_raw
    )
    if len(train_tiles) == 0:
        raise BadInputError(
            None,
            f"no training tile has {config.tile.min_points} points: lower tile.min_points "
            "or use denser scans",
        )
    return train_tiles, val_tiles, normalizer, val_parts


def train_model(
    clouds: Sequence[PointCloud],
    config: Config,
    out_dir: str | Path,
    *,
    resume: bool = False,
    init: str | Path | None = None,
    progress: bool = False,
    stop_after: int | None = None,
    on_epoch: Callable[[dict], None] | None = None,
) -> Path:
    """Train a network on labelled clouds; return the path of the best model file.

    Args:
        clouds: Labelled scans (``labels``; ``instance`` if known).
        config: The resolved configuration (tile, model and train sections are used).
        out_dir: Run folder; must be new or empty unless ``resume``.
        resume: Continue from ``out_dir/last.ckpt``.
        init: A model file to start from instead of random weights (fine-tuning, e.g. the
            shipped model on a user's own scans). The run takes that model's tiling,
            architecture, features and feature scaling in place of ``config``'s tile and
            model sections, and keeps a copy of it as ``out_dir/init.safetensors``, which
            ``resume`` starts from again.
        progress: Show progress bars.
        stop_after: Stop after this many epochs in this call (for tests of ``resume``).
        on_epoch: Called with each epoch's log row.
    """
    from tqdm import tqdm

    from pointcrack3d.model import PointConvSegNet, feature_channels
    from pointcrack3d.predict import resolve_device
    from pointcrack3d.tiling import FeatureNormalizer, jitter

    refine_mode(config)  # checked now, not after the last epoch
    out = Path(out_dir)
    ckpt_path = out / "last.ckpt"
    if resume and not ckpt_path.is_file():
        raise BadInputError(ckpt_path, "nothing to resume: no checkpoint in the run folder")
    if not resume and out.exists() and any(out.iterdir()):
        raise BadInputError(out, "run folder is not empty; use --resume or a new folder")
    out.mkdir(parents=True, exist_ok=True)
    init_path = out / "init.safetensors"
    start_from = None
    if init is not None and not resume:
        load_init(init, config)  # a readable model file, before anything is copied
        shutil.copyfile(init, init_path)
    if init_path.is_file():
        start_from, config = load_init(init_path, config)
    tc = config.train
    if tc.threads > 0:
        torch.set_num_threads(tc.threads)
    device = resolve_device(tc.device)

    # Data: the split and the tiles are a pure function of the seed, so resume rebuilds them.
    given = None
    if start_from is not None and start_from.features:
        given = FeatureNormalizer.from_dict(start_from.normalizer)
    train_tiles, val_tiles, normalizer, val_clouds = prepare_data(clouds, config, given)
    features = config.model.features
    pos = float(train_tiles.labels.mean())

    torch.manual_seed(tc.seed)
    if start_from is None:
        model = PointConvSegNet(feature_channels(features), config.model, pos_fraction=pos)
    else:
        model = start_from.model
    model = model.to(device)
    optim = torch.optim.Adam(model.parameters(), lr=tc.lr, betas=(0.9, 0.999), eps=1e-7)
    sched = torch.optim.lr_scheduler.StepLR(optim, step_size=tc.lr_step, gamma=tc.lr_gamma)
    start, best_f1 = 0, -1.0
    if resume:
        state = torch.load(ckpt_path, map_location=device, weights_only=True)
        model.load_state_dict(state["model"])
        optim.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start, best_f1 = int(state["epoch"]), float(state["best_f1"])
    else:
        save_config(config, out / "config.yaml")

    meta = {
        "trained_on": [str(c.meta.get("path", "<memory>")) for c in clouds],
        "train_tiles": len(train_tiles),
        "val_tiles": len(val_tiles),
        "pos_fraction": pos,
        "config": config_to_dict(config),
    }
    if start_from is not None:
        meta["init"] = {"path": str(init or init_path), "meta": start_from.meta}
    norm_dict = normalizer.to_dict() if normalizer is not None else {}

    def bundle(extra: dict) -> ModelBundle:
        return ModelBundle(
            model=model,
            features=tuple(features),
            normalizer=norm_dict,
            tile=config.tile,
            meta={**meta, **extra},
        )

    writer = _tensorboard(out / "tb")
    log_path = out / "log.csv"
    if not resume:
        with open(log_path, "w", newline="") as fh:
            csv.writer(fh).writerow(LOG_COLUMNS)
    bs = max(1, tc.batch_size)
    clip = tc.jitter_clip / config.tile.size
    sigma = tc.jitter_sigma / config.tile.size
    end = tc.epochs if stop_after is None else min(tc.epochs, start + stop_after)
    best_path = out / "model.safetensors"
    for epoch in range(start, end):
        t0 = time.perf_counter()
        rng = np.random.default_rng([tc.seed, 1000 + epoch])
        torch.manual_seed(tc.seed * 100_003 + epoch)
        model.train()
        order = rng.permutation(len(train_tiles))
        total, seen = 0.0, 0
        bar = tqdm(
            range(0, len(order), bs),
            desc=f"epoch {epoch + 1}/{tc.epochs}",
            disable=not progress,
            leave=False,
        )
        for i in bar:
            idx = np.sort(order[i : i + bs])
            if idx.size < 2 and len(order) > 1:  # batch norm needs two tiles
                continue
            coords = jitter(train_tiles.coords[idx], rng, sigma=sigma, clip=clip)
            x = torch.from_numpy(coords.astype(np.float32)).to(device)
            f = torch.from_numpy(train_tiles.feats[idx]).to(device) if features else None
            y = torch.from_numpy(train_tiles.labels[idx]).to(device)
            w = None
            if train_tiles.weights is not None:
                w = torch.from_numpy(train_tiles.weights[idx]).to(device)
            loss = _loss(model(x, f), y, config, w)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            total += float(loss.detach()) * idx.size
            seen += idx.size
            bar.set_postfix(loss=f"{total / max(seen, 1):.4f}")
        lr = optim.param_groups[0]["lr"]
        sched.step()
        val = _evaluate(model, val_tiles, config, device)
        row = {
            "epoch": epoch + 1,
            "lr": lr,
            "train_loss": total / max(seen, 1),
            "val_loss": val["val_loss"],
            "val_precision": val["precision"],
            "val_recall": val["recall"],
            "val_f1": val["f1"],
            "val_threshold": val["threshold"],
            "val_best_f1": val["best_f1"],
            "seconds": time.perf_counter() - t0,
        }
        with open(log_path, "a", newline="") as fh:
            csv.writer(fh).writerow([row[c] for c in LOG_COLUMNS])
        if writer is not None:
            for key in LOG_COLUMNS[1:]:
                writer.add_scalar(key, row[key], epoch + 1)
            writer.flush()
        # The best model is the one with the best F1 at its own best threshold, which detect
        # then uses (the F1 at 0.5 ranks models by a threshold they will not be run at).
        f1 = val["best_f1"] if not math.isnan(val["best_f1"]) else -row["train_loss"]
        extra = {"epoch": epoch + 1, "val": val}
        if not math.isnan(val["threshold"]):
            extra.update(threshold=val["threshold"], threshold_val_f1=val["best_f1"])
        if f1 > best_f1 or not best_path.exists():
            best_f1 = f1
            save_model(bundle(extra), best_path, overwrite=True)
        save_model(bundle(extra), out / "last.safetensors", overwrite=True)
        _save_checkpoint(ckpt_path, model, optim, sched, epoch + 1, best_f1)
        if on_epoch is not None:
            on_epoch(row)
    if writer is not None:
        writer.close()
    if end == tc.epochs and val_clouds:
        from pointcrack3d.model_file import load_model

        best = load_model(best_path)
        chosen = calibrate_detection(best, val_clouds, config)
        best.refiner = chosen.pop("refiner", None)
        best.meta.update(chosen)
        save_model(best, best_path, overwrite=True)
    return best_path


def load_init(path: str | Path, config: Config) -> tuple[ModelBundle, Config]:
    """The model to fine-tune and ``config`` with its tile and model sections (see
    :func:`train_model`'s ``init``)."""
    from pointcrack3d.model_file import load_model

    path = Path(path)
    bundle = load_model(path)
    if bundle.members:
        raise BadInputError(
            path, f"an ensemble of {len(bundle.networks)} networks: fine-tune one network"
        )
    model_cfg = bundle.model.config
    if tuple(bundle.features) != tuple(model_cfg.features):
        raise BadInputError(path, "the model's features and its architecture disagree")
    return bundle, replace(config, tile=bundle.tile, model=model_cfg)


def _save_checkpoint(path: Path, model, optim, sched, epoch: int, best_f1: float) -> None:
    from pointcrack3d.io.atomic import atomic_path

    state = {
        "model": model.state_dict(),
        "optimizer": optim.state_dict(),
        "scheduler": sched.state_dict(),
        "epoch": epoch,
        "best_f1": best_f1,
    }
    with atomic_path(path, overwrite=True) as tmp:
        torch.save(state, tmp)


def _tensorboard(folder: Path):
    """A TensorBoard writer, or None when the tensorboard extra is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(folder))
