"""Labelled scans made ready for training (paper §IV-A).

Crack instances from labels, the split of each scan's cracks into training and validation parts,
crack-centred training sets, per-crack loss weights, augmentation (translated copies and
jitter) and the training tiles with their normalised features.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import MAX_CRACK_WEIGHT, Config
from pointcrack3d.errors import BadInputError, ConfigError

RngLike = np.random.Generator | int | None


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
    from pointcrack3d.features import FEATURE_COLUMNS, cloud_features
    from pointcrack3d.tiling import iter_tiles, tile_coordinates

    features = config.model.features
    coords, feats, labels, weights = [], [], [], []
    for ci, cloud in enumerate(clouds):
        rng = np.random.default_rng([seed, ci])
        offsets = augment_offsets(rng, copies) if copies > 0 else np.zeros((1, 3))
        raw = None
        if features and raw_features is not None:
            raw = raw_features[ci]
        elif features:
            raw = cloud_features(
                cloud, features, config.tile.descriptor_spacing, normalizer.scan_scaling
            )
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
        normalizer: The :class:`~pointcrack3d.features.FeatureNormalizer` to scale features
            with (a model's own, to fine-tune it); by default fitted on the training parts.

    Returns:
        (train_tiles, val_tiles, normalizer or None, val_clouds): the last are the validation
        parts of the scans (:func:`validation_clouds`), for :func:`calibrate_detection`.
    """
    from pointcrack3d.features import FeatureNormalizer, cloud_features

    tc = config.train
    features = config.model.features
    # A given normaliser (fine-tuning) keeps the per-scan rule its model was trained with.
    scaling = normalizer.scan_scaling if normalizer is not None else config.model.scan_scaling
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
            raw = cloud_features(cloud, features, config.tile.descriptor_spacing, scaling)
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
        normalizer = FeatureNormalizer.fit(np.concatenate(train_raw), scaling)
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


def split_by_crack(
    instance: np.ndarray,
    fractions: tuple[float, float, float] = (2 / 3 * 2 / 3, 2 / 3 * 1 / 3, 1 / 3),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split crack instances into train / val / test ids (paper §IV-A: 2/3 train, 2:1 train:val).

    Every crack goes whole to one part; with at least three cracks no part is empty.

    Args:
        instance: Per-point instance ids, (N,) (0 = no crack).
        fractions: Shares of the cracks for train, val and test; they must sum to 1.
        seed: Seed of the shuffle.

    Returns:
        Sorted int32 crack ids of train, val and test.
    """
    f = np.asarray(fractions, dtype=np.float64)
    if f.shape != (3,) or (f < 0).any() or abs(f.sum() - 1) > 1e-6:
        raise BadInputError(
            None, f"fractions {tuple(fractions)}: need three shares >= 0 summing to 1"
        )
    ids = np.unique(np.asarray(instance))
    ids = ids[ids > 0].astype(np.int32)
    ids = np.random.default_rng(seed).permutation(ids)
    k = ids.size
    counts = np.floor(f * k).astype(int)
    for j in np.argsort(-(f * k - counts))[: k - counts.sum()]:  # largest remainders
        counts[j] += 1
    if k >= 3:
        for j in range(3):  # no empty part where a share was asked for
            if counts[j] == 0 and f[j] > 0:
                counts[j] += 1
                counts[int(np.argmax(counts))] -= 1
    a, b = counts[0], counts[0] + counts[1]
    return np.sort(ids[:a]), np.sort(ids[a:b]), np.sort(ids[b:])


def crack_centred(
    cloud: PointCloud, crack_ids: np.ndarray | None = None, distance: float = 0.15
) -> np.ndarray:
    """Indices of a crack-centred training set (paper §IV-A).

    The points of the given cracks plus the surface points (label 0) within ``distance``
    metres (inclusive) of any of those crack points, i.e. within ``distance`` of a crack edge.
    Points of other cracks are left out.

    Args:
        cloud: A cloud with ``instance`` (and ``labels``; without them instance > 0 is a crack).
        crack_ids: Instance ids to keep (None = every crack).
        distance: Surface kept within this distance of a crack, metres (>= 0).

    Returns:
        Sorted int64 point indices.
    """
    if cloud.instance is None:
        raise BadInputError(cloud.meta.get("path"), "crack_centred needs per-point instance ids")
    if not distance >= 0:
        raise BadInputError(None, f"distance {distance}: must be >= 0 metres")
    from scipy.spatial import cKDTree

    inst = cloud.instance
    crack = inst > 0 if cloud.labels is None else (cloud.labels > 0) | (inst > 0)
    ids = (
        np.unique(inst[inst > 0]) if crack_ids is None else np.asarray(crack_ids, dtype=inst.dtype)
    )
    chosen = np.flatnonzero(np.isin(inst, ids) & crack)
    if chosen.size == 0:
        return chosen.astype(np.int64)
    centre = cloud.xyz[chosen].mean(axis=0)
    pts = cloud.xyz[chosen] - centre
    surface = np.flatnonzero(~crack)
    lo, hi = pts.min(axis=0) - distance, pts.max(axis=0) + distance
    near = cloud.xyz[surface] - centre
    box = np.all((near >= lo) & (near <= hi), axis=1)
    surface, near = surface[box], near[box]
    if surface.size:
        bound = distance * (1 + 1e-9) + 1e-12  # inclusive, forgiving float rounding
        dist, _ = cKDTree(pts).query(near, distance_upper_bound=bound, workers=-1)
        surface = surface[dist <= bound]
    return np.union1d(chosen, surface).astype(np.int64)


def augment_offsets(rng: RngLike, copies: int = 10, max_shift: float = 0.5) -> np.ndarray:
    """Translations of the training cloud before tiling (paper §IV-A).

    Each copy moves along a random non-empty subset of the axes (each axis with probability
    1/2), by U[0, max_shift] metres on each chosen axis.

    Returns:
        (copies, 3) float64 offsets.
    """
    gen = np.random.default_rng(rng)
    if copies < 0:
        raise BadInputError(None, f"copies must be >= 0, got {copies}")
    chosen = gen.random((copies, 3)) < 0.5
    none = ~chosen.any(axis=1)
    chosen[none, gen.integers(0, 3, int(none.sum()))] = True
    return np.where(chosen, gen.uniform(0.0, max_shift, (copies, 3)), 0.0)


def jitter(
    xyz: np.ndarray,
    rng: RngLike,
    sigma: float = 0.001,
    clip: float = 0.005,
) -> np.ndarray:
    """Per-point jitter ``sigma * N(0, 1)`` clipped to ``[-clip, clip]`` (paper §IV-A).

    Args:
        xyz: (..., 3) coordinates; a new array is returned, floating dtype kept.
        rng: Generator or seed.
        sigma: Standard deviation, in the units of ``xyz``.
        clip: Largest displacement per coordinate.
    """
    xyz = np.asarray(xyz)
    dtype = xyz.dtype if np.issubdtype(xyz.dtype, np.floating) else np.float64
    noise = np.clip(sigma * np.random.default_rng(rng).standard_normal(xyz.shape), -clip, clip)
    return (xyz + noise).astype(dtype)
