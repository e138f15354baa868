"""Detection: per-point crack probabilities, crack instances and their measurements.

``predict_cloud`` runs the network over the tiles of a cloud and merges the tile outputs back
onto every input point (paper §III-C step 1); ``detect_cloud`` then thresholds, clusters and
measures (steps 2–4) and times each stage.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import DetectConfig
from pointcrack3d.errors import BadInputError, ConfigError, PointCrackError
from pointcrack3d.model_file import ModelBundle


def resolve_device(name: str) -> torch.device:
    """``"auto"`` is CUDA when present, else the CPU; ``"cuda"`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise PointCrackError("--device cuda: no CUDA device is available (use --device cpu)")
    if name != "cpu" and not name.startswith("cuda"):
        raise PointCrackError(f"--device {name!r}: expected cpu, cuda or auto")
    return torch.device(name)


def _batches(iterable: Iterator, size: int) -> Iterator[list]:
    batch: list = []
    for item in iterable:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def predict_cloud(
    cloud: PointCloud,
    bundle: ModelBundle,
    *,
    stride: float | None = None,
    n_points: int | None = None,
    batch_size: int = 8,
    device: str | torch.device = "cpu",
    progress: bool = False,
    timings: dict[str, float] | None = None,
    refine: bool = True,
) -> np.ndarray:
    """Crack probability of every point of ``cloud``.

    Tiles the cloud with the model's tile size and ``stride`` (default: the tile size), runs
    the network (an ensemble's networks, their probabilities averaged) on batches of tiles,
    and gives each input point the mean probability of the samples that stand for it over
    every tile that holds it; then, where the model has a point refiner and ``refine`` is
    true, scores its likely crack points again (:mod:`pointcrack3d.refine`).

    Args:
        n_points: Points per tile (default: the model's training tiles').
        timings: If given, seconds spent tiling (with the input features), in the network,
            merging and refining are added to it under "tile", "network", "merge" and
            "refine".
        refine: Run the model's point refiner, if it has one.

    Returns:
        (N,) float32 in [0, 1].
    """
    from tqdm import tqdm

    from pointcrack3d.merge import ProbabilityMerger
    from pointcrack3d.tiling import CloudFeatures, FeatureNormalizer, iter_tiles, tile_coordinates

    device = torch.device(device)
    tile_cfg = bundle.tile
    if n_points is not None:
        if isinstance(n_points, bool) or int(n_points) != n_points or n_points < 1:
            raise ConfigError(f"detect n_points must be a whole number >= 1, got {n_points!r}")
        tile_cfg = replace(tile_cfg, n_points=int(n_points))
    clock = time.perf_counter()
    source = None
    if bundle.features:
        source = CloudFeatures(cloud, bundle.features, bundle.tile.descriptor_spacing)
    normalizer = FeatureNormalizer.from_dict(bundle.normalizer) if bundle.features else None
    merger = ProbabilityMerger(len(cloud))
    tiles = iter_tiles(cloud.xyz, tile_cfg, rng=0, for_training=False, stride=stride)
    bar = tqdm(desc="tiles", unit="tile", disable=not progress, leave=False)
    networks = [net.to(device).eval() for net in bundle.networks]
    spent = {"tile": 0.0, "network": 0.0, "merge": 0.0}
    with torch.inference_mode():
        for batch in _batches(tiles, max(1, batch_size)):
            coords = np.stack([tile_coordinates(cloud.xyz, t, tile_cfg.size) for t in batch])
            feats = None
            if source is not None:
                feats = np.stack([normalizer.transform(source.take(t.sample)) for t in batch])
            now = time.perf_counter()
            spent["tile"] += now - clock
            clock = now
            xyz_t = torch.from_numpy(coords).to(device)
            feat_t = None if feats is None else torch.from_numpy(feats.astype(np.float32))
            if feat_t is not None:
                feat_t = feat_t.to(device)
            probs = torch.sigmoid(networks[0](xyz_t, feat_t)).float()
            for net in networks[1:]:  # an ensemble: the mean of its networks' probabilities
                probs += torch.sigmoid(net(xyz_t, feat_t)).float()
            probs = (probs / len(networks)).cpu().numpy()
            now = time.perf_counter()
            spent["network"] += now - clock
            clock = now
            for t, p in zip(batch, probs, strict=True):
                merger.add(t, p)
            bar.update(len(batch))
            now = time.perf_counter()
            spent["merge"] += now - clock
            clock = now
    bar.close()
    result = merger.result()
    now = time.perf_counter()
    spent["merge"] += now - clock
    if refine and bundle.refiner is not None:
        from pointcrack3d.refine import refine_probs

        result = refine_probs(cloud.xyz, result, source, bundle.refiner)
        spent["refine"] = time.perf_counter() - now
    if timings is not None:
        for key, value in spent.items():
            timings[key] = timings.get(key, 0.0) + value
    return result


def resolve_detect_config(config: DetectConfig, bundle: ModelBundle) -> DetectConfig:
    """``config`` with Δ_H, Δ_r, Δ_n, Δ_p, Δ_S, the split angle and the core step filled in:
    the given ones, else the model's, else the paper's Δ_H, Δ_r and Δ_n and neither Δ_p, Δ_S
    nor splitting; and the tile stride and points per tile, when not given, those the model's
    values were chosen at (none recorded: its training tiles')."""

    from pointcrack3d.config import PAPER_MIN_POINTS, PAPER_RADIUS, PAPER_THRESHOLD

    meta = bundle.meta
    fill = {
        "threshold": float(meta.get("threshold", PAPER_THRESHOLD)),
        "radius": float(meta.get("radius", PAPER_RADIUS)),
        "min_points": int(meta.get("min_points", PAPER_MIN_POINTS)),
        "min_mean_prob": float(meta.get("min_mean_prob", 0.0)),
        "seed_threshold": float(meta.get("seed_threshold", 0.0)),
        "split_angle": float(meta.get("split_angle", 0.0)),
        "core_step": float(meta.get("core_step", 0.0)),
    }
    fill.update(recorded_tiling(bundle))
    fill["descriptor_spacing"] = float(bundle.tile.descriptor_spacing or 0.0)
    return replace(config, **{k: v for k, v in fill.items() if getattr(config, k) is None})


def with_descriptor_spacing(bundle: ModelBundle, spacing: float | None) -> ModelBundle:
    """``bundle`` with its shape descriptors computed at ``spacing`` (None: as it is; 0: among
    every point), the network unchanged."""
    if spacing is None:
        return bundle
    if not (np.isfinite(spacing) and spacing >= 0):
        raise ConfigError(f"detect.descriptor_spacing must be >= 0 (0 = off), got {spacing!r}")
    tile = replace(bundle.tile, descriptor_spacing=float(spacing) if spacing > 0 else None)
    return replace(bundle, tile=tile)


def recorded_tiling(bundle: ModelBundle) -> dict[str, Any]:
    """The tile ``stride`` and ``n_points`` a model's detection values were chosen at, where
    recorded (``{}`` for a model calibrated at its training tiles)."""
    meta = bundle.meta
    tiling: dict[str, Any] = {}
    if meta.get("stride") is not None:
        tiling["stride"] = float(meta["stride"])
    if meta.get("n_points") is not None:
        tiling["n_points"] = int(meta["n_points"])
    return tiling


@dataclass
class Detection:
    """What detection found in one cloud.

    Attributes:
        probs: (N,) float32 crack probability per input point.
        crack_ids: (N,) int32, 0 = no crack, 1..K = crack instance.
        cracks: One measurement per crack, in id order.
        timings: Seconds per stage ("tile", "network", "merge", "refine", "cluster", "measure").
    """

    probs: np.ndarray
    crack_ids: np.ndarray
    cracks: list
    timings: dict[str, float] = field(default_factory=dict)


def detect_cloud(
    cloud: PointCloud,
    bundle: ModelBundle,
    config: DetectConfig = DetectConfig(),
    *,
    progress: bool = False,
) -> Detection:
    """Probabilities, crack instances (threshold Δ_H, radius Δ_r, size Δ_n, mean probability
    Δ_p, seed threshold Δ_S, split angle, core step) and measurements.

    A ``config.threshold``, ``radius``, ``min_points``, ``min_mean_prob``, ``seed_threshold``,
    ``split_angle`` or ``core_step`` of None takes the model's own (see
    :func:`resolve_detect_config`).
    """
    from pointcrack3d.cluster import cluster_cracks
    from pointcrack3d.measure import measure_cracks, surface_near

    if len(cloud) == 0:
        raise BadInputError(cloud.meta.get("path"), "the cloud has no points")
    config = resolve_detect_config(config, bundle)
    own = float(bundle.tile.descriptor_spacing or 0.0)
    if bundle.refiner is not None and config.refine and config.descriptor_spacing != own:
        raise ConfigError(
            f"the model's point refiner was fitted on shape descriptors at a spacing of {own:g} m "
            f"(0 = every point) and would be given others at {config.descriptor_spacing:g} m: "
            "calibrate the model with --descriptor-spacing and --refine, or detect with "
            "--no-refine"
        )
    bundle = with_descriptor_spacing(bundle, config.descriptor_spacing)
    timings: dict[str, float] = {}
    probs = predict_cloud(
        cloud,
        bundle,
        stride=config.stride,
        n_points=config.n_points,
        batch_size=config.batch_size,
        device=resolve_device(config.device),
        progress=progress,
        timings=timings,
        refine=config.refine,
    )
    t1 = time.perf_counter()
    crack_ids = cluster_cracks(
        cloud.xyz,
        probs,
        threshold=config.threshold,
        radius=config.radius,
        min_points=config.min_points,
        min_mean_prob=config.min_mean_prob,
        seed_threshold=config.seed_threshold,
        split_angle=config.split_angle,
        core_step=config.core_step,
    )
    t2 = time.perf_counter()
    surface = surface_near(cloud.xyz, crack_ids > 0)
    cracks = measure_cracks(cloud.xyz, crack_ids, probs, surface_xyz=surface)
    t3 = time.perf_counter()
    timings.update({"cluster": t2 - t1, "measure": t3 - t2})
    return Detection(probs=probs, crack_ids=crack_ids, cracks=cracks, timings=timings)


def detection_outputs(out_dir: str | Path, stem: str, suffix: str) -> dict[str, Path]:
    """The files ``detect`` writes for one scan: labelled cloud, crack table CSV and JSON."""
    out = Path(out_dir)
    return {
        "cloud": out / f"{stem}.cracks{suffix}",
        "csv": out / f"{stem}.cracks.csv",
        "json": out / f"{stem}.cracks.json",
    }


def write_detection(
    cloud: PointCloud,
    detection: Detection,
    outputs: dict[str, Path],
    *,
    overwrite: bool = False,
) -> PointCloud:
    """Write the labelled cloud (every input point and attribute + crack_prob, crack_id) and
    the crack table; return the labelled cloud."""
    from pointcrack3d.io import write_cloud
    from pointcrack3d.measure import write_crack_table

    labelled = cloud.with_fields(
        crack_prob=detection.probs.astype(np.float32),
        crack_id=detection.crack_ids.astype(np.int32),
    )
    write_cloud(labelled, outputs["cloud"], overwrite=overwrite)
    write_crack_table(detection.cracks, outputs["csv"], outputs["json"], overwrite=overwrite)
    return labelled
