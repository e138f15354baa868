"""Detection, the path of one scan: probabilities, crack instances and their measurements.

``predict_cloud`` runs the network over the tiles of a cloud and merges the tile outputs back
onto every input point (paper §III-C step 1); ``detect_cloud`` then thresholds, clusters and
measures (steps 2–4) and times each stage.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from pointcrack3d.allocator import reuse_freed_memory
from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import DetectConfig, DetectionParams
from pointcrack3d.errors import BadInputError, ConfigError, PointCrackError
from pointcrack3d.model.file import ModelBundle


def resolve_device(name: str) -> torch.device:
    """``"auto"`` is CUDA when present, else the CPU; ``"cuda"`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise PointCrackError("--device cuda: no CUDA device is available (use --device cpu)")
    if name != "cpu" and not name.startswith("cuda"):
        raise PointCrackError(f"--device {name!r}: expected cpu, cuda or auto")
    return torch.device(name)


#: Tiles per network call by device type, when the configuration gives none.
BATCH_SIZES = {"cpu": 8, "cuda": 64}


def batch_size_for(batch_size: int | None, device: torch.device) -> int:
    """``batch_size``, or the default of :data:`BATCH_SIZES` for ``device``."""
    return int(batch_size) if batch_size else BATCH_SIZES.get(device.type, 8)


def _batches(iterable: Iterator, size: int) -> Iterator[list]:
    batch: list = []
    for item in iterable:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _take_once(source, index: np.ndarray) -> np.ndarray:
    """``source.take(index)`` with each point worked out once: a tile of fewer points than the
    network takes repeats some (a point's features do not depend on the others')."""
    distinct, first, inverse = np.unique(index, return_index=True, return_inverse=True)
    if distinct.size == index.size:
        return source.take(index)
    order = np.argsort(first)  # the distinct points in the order they first come
    row = np.empty(distinct.size, np.int64)
    row[order] = np.arange(distinct.size)
    return source.take(index[first[order]])[row[inverse.reshape(-1)]]


def predict_cloud(
    cloud: PointCloud,
    bundle: ModelBundle,
    *,
    stride: float | None = None,
    n_points: int | None = None,
    batch_size: int | None = None,
    device: str | torch.device = "cpu",
    progress: bool = False,
    timings: dict[str, float] | None = None,
    block: BlockContext | None = None,
) -> np.ndarray:
    """Crack probability of every point of ``cloud``.

    Tiles the cloud with the model's tile size and ``stride`` (default: the tile size), runs
    the network on batches of tiles, and gives each input point the mean probability of the
    samples that stand for it over every tile that holds it.

    Args:
        n_points: Points per tile (default: the model's training tiles').
        batch_size: Tiles per network call (default: :func:`batch_size_for` the device).
        timings: If given, seconds spent tiling (with the input features), in the network
            and merging are added to it under "tile", "network" and "merge".
        block: When ``cloud`` is a block of a larger scan (:mod:`pointcrack3d.blocks`): the
            scan's tile grid and statistics, and the cubes to run; the points those cubes do
            not cover get NaN.

    Each cube's samples are seeded by its place on the grid (``iter_tiles(cube_seeds=True)``),
    so a cube gives the same probabilities whichever other cubes the cloud holds.

    Returns:
        (N,) float32 in [0, 1].
    """
    from tqdm import tqdm

    from pointcrack3d.features import CloudFeatures, FeatureNormalizer, RangeCheck
    from pointcrack3d.merge import ProbabilityMerger
    from pointcrack3d.tiling import iter_tiles, tile_coordinates

    if getattr(bundle.model, "pointwise", False):  # a baseline scores points, not tiles
        clock = time.perf_counter()
        probs = bundle.model.cloud_probs(cloud, bundle.tile.descriptor_spacing)
        if timings is not None:
            timings["features"] = timings.get("features", 0.0) + time.perf_counter() - clock
        return probs
    device = torch.device(device)
    tile_cfg = bundle.tile
    if n_points is not None:
        if isinstance(n_points, bool) or int(n_points) != n_points or n_points < 1:
            raise ConfigError(f"detect n_points must be a whole number >= 1, got {n_points!r}")
        tile_cfg = replace(tile_cfg, n_points=int(n_points))
    clock = time.perf_counter()
    source = normalizer = check = None
    if bundle.features:
        normalizer = FeatureNormalizer.from_dict(bundle.normalizer)
        source = CloudFeatures(
            cloud,
            bundle.features,
            bundle.tile.descriptor_spacing,
            normalizer.scan_scaling,
            scan_stats=None if block is None else block.scan_stats,
            origin=None if block is None else block.origin,
        )
        check = RangeCheck(normalizer, bundle.features)
    merger = ProbabilityMerger(len(cloud))
    tiles = iter_tiles(
        cloud.xyz,
        tile_cfg,
        rng=0,
        for_training=False,
        stride=stride,
        anchor=None if block is None else block.anchor,
        cubes=None if block is None else block.cubes,
        cube_seeds=True,
        axis=None if block is None else block.axis,
    )
    bar = tqdm(desc="tiles", unit="tile", disable=not progress, leave=False)
    network = bundle.model.to(device).eval()
    spent = {"tile": 0.0, "network": 0.0, "merge": 0.0}
    with torch.inference_mode():
        for batch in _batches(tiles, batch_size_for(batch_size, device)):
            coords = np.stack([tile_coordinates(cloud.xyz, t, tile_cfg.size) for t in batch])
            feats = None
            if source is not None:
                # One call for the batch: the neighbour searches run on more points at once
                raw = _take_once(source, np.concatenate([t.sample for t in batch]))
                raw = raw.reshape(len(batch), -1, raw.shape[1])
                check.add(raw)
                feats = normalizer.transform(raw)
            now = time.perf_counter()
            spent["tile"] += now - clock
            clock = now
            xyz_t = torch.from_numpy(coords).to(device)
            feat_t = None if feats is None else torch.from_numpy(feats.astype(np.float32))
            if feat_t is not None:
                feat_t = feat_t.to(device)
            probs = torch.sigmoid(network(xyz_t, feat_t)).float().cpu().numpy()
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
    if block is not None:
        if block.check is not None and check is not None:
            block.check.merge(check)
        check = None
    for message in check.messages() if check is not None else ():
        warnings.warn(f"{cloud.meta.get('path', 'cloud')}: {message}", RuntimeWarning, stacklevel=2)
    result = merger.result() if block is None else merger.partial()
    spent["merge"] += time.perf_counter() - clock
    if timings is not None:
        for key, value in spent.items():
            timings[key] = timings.get(key, 0.0) + value
    return result


@dataclass(frozen=True)
class BlockContext:
    """What a block of a scan needs of the whole scan to give the whole scan's probabilities.

    Attributes:
        anchor: (3,) the scan's tile grid anchor.
        cubes: ``(lo, hi)`` cube index ranges of the tiles to run.
        origin: (3,) the scan's minimum corner (the descriptors' frame).
        scan_stats: The scan's :func:`~pointcrack3d.features.scan_statistics`.
        axis: The scan's longest axis (the tiles' slab axis).
        check: A :class:`~pointcrack3d.features.RangeCheck` the block's counts are added to
            (None: not checked).
    """

    anchor: np.ndarray
    cubes: tuple[np.ndarray, np.ndarray]
    origin: np.ndarray
    scan_stats: dict
    axis: int
    check: object | None = None


def detection_params(config: DetectConfig, bundle: ModelBundle) -> DetectionParams:
    """The detection values a scan is run with: ``config``'s where given, else the model's
    (the paper's Table V for a model without them)."""
    return config.resolve(bundle.detection)


def resolved_config(config: DetectConfig, bundle: ModelBundle) -> DetectConfig:
    """``config`` with every value detection will use filled in, as written next to its
    outputs: the detection values, and the tiling and descriptor spacing of the model."""
    params = detection_params(config, bundle)
    filled = {k: v for k, v in dataclasses.asdict(params).items() if v is not None}
    filled.setdefault("stride", float(bundle.tile.stride))
    filled.setdefault("n_points", int(bundle.tile.n_points))
    if config.descriptor_spacing is None:
        filled["descriptor_spacing"] = float(bundle.tile.descriptor_spacing or 0.0)
    return replace(config, **filled)


def with_descriptor_spacing(bundle: ModelBundle, spacing: float | None) -> ModelBundle:
    """``bundle`` with its shape descriptors computed at ``spacing`` (None: as it is; 0: among
    every point), the network unchanged."""
    if spacing is None:
        return bundle
    if not (np.isfinite(spacing) and spacing >= 0):
        raise ConfigError(f"detect.descriptor_spacing must be >= 0 (0 = off), got {spacing!r}")
    tile = replace(bundle.tile, descriptor_spacing=float(spacing) if spacing > 0 else None)
    return replace(bundle, tile=tile)


@dataclass
class Detection:
    """What detection found in one cloud.

    Attributes:
        probs: (N,) float32 crack probability per input point.
        crack_ids: (N,) int32, 0 = no crack, 1..K = crack instance.
        cracks: One measurement per crack, in id order.
        params: The detection values used.
        timings: Seconds per stage ("tile", "network", "merge", "cluster", "measure").
    """

    probs: np.ndarray
    crack_ids: np.ndarray
    cracks: list
    params: DetectionParams = field(default_factory=DetectionParams)
    timings: dict[str, float] = field(default_factory=dict)


def detect_cloud(
    cloud: PointCloud,
    bundle: ModelBundle,
    config: DetectConfig = DetectConfig(),
    *,
    progress: bool = False,
) -> Detection:
    """Probabilities, crack instances and their measurements (paper §III-C).

    The detection values are ``config``'s where given, else the model's
    (:func:`detection_params`); ``config`` also sets the tiling, batch size and device.
    Points with NaN or infinite coordinates are left out of every stage and get
    ``crack_prob`` NaN and ``crack_id`` 0, so the result still has a row for every point.
    """
    finite = np.isfinite(cloud.xyz).all(axis=1)
    if len(cloud) == 0 or not finite.any():
        raise BadInputError(cloud.meta.get("path"), "the cloud has no points with finite xyz")
    if finite.all():
        return _detect_finite(cloud, bundle, config, progress)
    found = _detect_finite(cloud.subset(finite), bundle, config, progress)
    probs = np.full(len(cloud), np.nan, dtype=found.probs.dtype)
    probs[finite] = found.probs
    crack_ids = np.zeros(len(cloud), dtype=found.crack_ids.dtype)
    crack_ids[finite] = found.crack_ids
    return replace(found, probs=probs, crack_ids=crack_ids)


@reuse_freed_memory()
def _detect_finite(
    cloud: PointCloud, bundle: ModelBundle, config: DetectConfig, progress: bool
) -> Detection:
    from pointcrack3d.cluster import cluster_cracks
    from pointcrack3d.measure import measure_cracks, surface_near

    params = detection_params(config, bundle)
    bundle = with_descriptor_spacing(bundle, config.descriptor_spacing)
    timings: dict[str, float] = {}
    probs = predict_cloud(
        cloud,
        bundle,
        stride=params.stride,
        n_points=params.n_points,
        batch_size=config.batch_size,
        device=resolve_device(config.device),
        progress=progress,
        timings=timings,
    )
    t1 = time.perf_counter()
    crack_ids = cluster_cracks(cloud.xyz, probs, params)
    t2 = time.perf_counter()
    surface = surface_near(cloud.xyz, crack_ids > 0)
    cracks = measure_cracks(cloud.xyz, crack_ids, probs, surface_xyz=surface)
    t3 = time.perf_counter()
    timings.update({"cluster": t2 - t1, "measure": t3 - t2})
    return Detection(probs, crack_ids, cracks, params, timings)


def detection_name(path: str | Path) -> str | None:
    """The NAME of a file :func:`detection_outputs` names (``NAME.cracks.EXT``; the last
    ``.cracks.`` counts, as NAME may hold one), or None for another file."""
    name = Path(path).name
    return name.rsplit(".cracks.", 1)[0] if ".cracks." in name else None


def detection_outputs(out_dir: str | Path, stem: str, suffix: str) -> dict[str, Path]:
    """The files ``detect`` writes for one scan: labelled cloud, crack table CSV and JSON, the
    traces as GeoJSON and DXF, and the resolved configuration it was detected with."""
    out = Path(out_dir)
    return {
        "cloud": out / f"{stem}.cracks{suffix}",
        "csv": out / f"{stem}.cracks.csv",
        "json": out / f"{stem}.cracks.json",
        "geojson": out / f"{stem}.cracks.geojson",
        "dxf": out / f"{stem}.cracks.dxf",
        "config": out / f"{stem}.cracks.config.yaml",
    }


def write_detection(
    cloud: PointCloud,
    detection: Detection,
    outputs: dict[str, Path],
    *,
    overwrite: bool = False,
) -> PointCloud:
    """Write the labelled cloud (every input point and attribute + crack_prob, crack_id), the
    crack table and the traces (those of ``outputs`` given); return the labelled cloud."""
    from pointcrack3d.io import write_cloud
    from pointcrack3d.io.traces import write_dxf, write_geojson
    from pointcrack3d.measure import write_crack_table

    labelled = cloud.with_fields(
        crack_prob=detection.probs.astype(np.float32),
        crack_id=detection.crack_ids.astype(np.int32),
    )
    write_cloud(labelled, outputs["cloud"], overwrite=overwrite)
    write_crack_table(detection.cracks, outputs["csv"], outputs["json"], overwrite=overwrite)
    if "geojson" in outputs:
        write_geojson(detection.cracks, outputs["geojson"], overwrite=overwrite)
    if "dxf" in outputs:
        write_dxf(detection.cracks, outputs["dxf"], overwrite=overwrite)
    return labelled
