"""Detection of a scan of any size, block by block, in bounded memory, on one or more processes.

The scan is read in chunks (:mod:`pointcrack3d.io.chunks`) three times:

1. **Survey.** The points' count, extent and occupied tile cubes; from them the blocks.
2. **Buckets.** Each point goes to a temporary file of every block whose region holds it: a
   block is a box of ``side`` × ``side`` × ``side`` tile cubes (its core) on the scan's tile
   grid, and its region adds the cubes of the tiles that cover its core and a halo for the
   neighbourhoods of the shape descriptors and the contrast features
   (:data:`DESCRIPTOR_HALO`). Every ``N // 1e6``-th point's colour and intensity are kept for
   the per-scan scaling, as a whole-scan run takes them.
3. **Blocks.** Each block runs the network on the tiles that cover its core, with the scan's
   tile grid, cube seeds, slab axis, descriptor frame and scaling statistics, and keeps the
   probabilities of its core points: the probabilities of a whole-scan run. Blocks run one after
   another, or on Dask workers (:func:`dask_client`).

The crack candidates (points at or above Δ_H) of all blocks are then clustered as a whole-scan
run clusters them, a batch of whole connected components at a time
(:mod:`pointcrack3d.cluster_blocks`), a third pass writes the labelled cloud chunk by chunk and
gathers the surface near the cracks, and the cracks are measured. The result equals the
whole-scan run's (:func:`pointcrack3d.detect.detect_cloud`): the same ``crack_prob`` (to
float rounding of the mean over a point's tiles), the same crack ids and the same table,
wherever every descriptor neighbourhood lies within the halo (ties in distance between
neighbours go to the lower index, so a block and the whole scan choose alike).

Memory holds one block (and, in the parent, a batch of candidates, the crack points and the
surface near cracks), so the block side is chosen from ``memory_limit`` and the points per cube.
"""

from __future__ import annotations

import contextlib
import copy
import math
import re
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import DetectConfig, DetectionParams
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.model.file import ModelBundle

#: Metres beyond a block's tiles within which its points' descriptor and contrast
#: neighbourhoods are taken to lie (the 64 nearest points and their 8 nearest: a few
#: centimetres at 2–10 mm).
DESCRIPTOR_HALO = 0.15
#: Memory of the process before any block: Python, PyTorch, the model (measured:
#: ``python benchmarks/stream.py``).
BASE_BYTES = 500 * 2**20
#: Peak memory per point of a block's region while it runs (measured, as above).
BLOCK_BYTES_PER_POINT = 400
#: Added per point (of a block's region, or of a whole scan) where the model reads contrast
#: features: the scaled colour and intensity, and a k-d tree of their own where the shape
#: descriptors' does not serve (measured on 2 M points: 38 held and 42 at the peak beside the
#: descriptors, 63 without them).
CONTRAST_BYTES_PER_POINT = 64
#: Peak memory per point of a whole-scan run (measured, as above).
WHOLE_BYTES_PER_POINT = 300
#: Default ``--memory-limit``: a laptop's share.
DEFAULT_MEMORY_LIMIT = 4 * 2**30

_UNITS = {"": 1, "b": 1, "k": 2**10, "kb": 2**10, "m": 2**20, "mb": 2**20, "g": 2**30,
          "gb": 2**30, "t": 2**40, "tb": 2**40}  # fmt: skip


def parse_size(text: str | int) -> int:
    """Bytes of a size such as ``4GB``, ``512MB``, ``1.5g`` or ``1000000`` (binary units)."""
    if isinstance(text, int) and not isinstance(text, bool):
        value, unit = float(text), ""
    else:
        match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(text))
        if not match or match.group(2).lower() not in _UNITS:
            raise ConfigError(f"--memory-limit {text!r}: expected a size such as 4GB or 512MB")
        value, unit = float(match.group(1)), match.group(2).lower()
    size = int(value * _UNITS[unit])
    if size <= 0:
        raise ConfigError(f"--memory-limit {text!r}: must be more than 0 bytes")
    return size


def _size(n: float) -> str:
    return f"{n / 2**30:.1f} GB" if n >= 2**30 else f"{n / 2**20:.0f} MB"


@dataclass(frozen=True)
class BlockGrid:
    """Blocks of ``side`` tile cubes a side on a scan's tile grid.

    A point's cube is ``floor((xyz - anchor) / stride)`` per axis, as tiling computes it; its
    block is ``cube // side``. The region of block ``b`` spans the cubes
    ``[b * side - ext, (b + 1) * side + ext)`` per axis, ``ext = reach - 1 + halo``: every
    tile covering a core point and its descriptor halo.
    """

    anchor: np.ndarray
    stride: float
    side: int
    reach: int
    halo: int

    @property
    def ext(self) -> int:
        return self.reach - 1 + self.halo

    def cubes(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) int64 cube of each point."""
        return np.floor((np.asarray(xyz, np.float64) - self.anchor) / self.stride).astype(np.int64)

    def regions(self, cubes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(point, block) pairs: every block whose region holds each point, points in order."""
        lo = np.floor_divide(cubes - self.ext, self.side)
        hi = np.floor_divide(cubes + self.ext, self.side)
        n = hi - lo + 1
        reps = n.prod(axis=1)
        point = np.repeat(np.arange(len(cubes)), reps)
        within = np.arange(point.size) - np.repeat(np.cumsum(reps) - reps, reps)
        ny, nz = n[point, 1], n[point, 2]
        block = np.stack(
            [lo[point, 0] + within // (ny * nz), lo[point, 1] + (within // nz) % ny,
             lo[point, 2] + within % nz], axis=1,
        )  # fmt: skip
        return point, block

    def tile_box(self, block: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cube index range ``[lo, hi)`` of the tiles that cover the core of ``block``."""
        block = np.asarray(block, np.int64)
        return block * self.side - (self.reach - 1), (block + 1) * self.side


def plan_side(counts: dict, grid: BlockGrid, budget_points: int) -> int:
    """The largest block side (in cubes) whose every region holds at most ``budget_points``
    points, from the points per occupied cube; 1 when none does."""
    cubes = np.array(list(counts), np.int64).reshape(-1, 3)
    side = max(1, int(np.ptp(cubes, axis=0).max()) + 1 if len(cubes) else 1)
    while True:
        trial = BlockGrid(grid.anchor, grid.stride, side, grid.reach, grid.halo)
        _, worst = _worst(counts, trial)
        if worst <= budget_points or side == 1:
            return side
        side = max(1, int(side * max(0.5, min(0.9, math.sqrt(budget_points / worst)))))


@dataclass
class ScanSurvey:
    """What the first pass learns of a scan."""

    n: int = 0
    n_finite: int = 0
    lo: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    hi: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))
    cubes: dict = field(default_factory=dict)  # absolute cube (floor(xyz / stride)) -> points


def survey(reader, stride: float) -> ScanSurvey:
    """Pass 1 over ``reader`` (:class:`~pointcrack3d.io.chunks.ChunkReader`)."""
    out = ScanSurvey()
    for xyz in reader.survey():
        out.n += len(xyz)
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        out.n_finite += len(xyz)
        if not len(xyz):
            continue
        out.lo = np.minimum(out.lo, xyz.min(axis=0))
        out.hi = np.maximum(out.hi, xyz.max(axis=0))
        keys, counts = _row_counts(np.floor(xyz / stride).astype(np.int64))
        for key, count in zip(map(tuple, keys), counts.tolist(), strict=True):
            out.cubes[key] = out.cubes.get(key, 0) + count
    return out


def _row_ids(keys: np.ndarray) -> np.ndarray:
    """One int64 per row of (n, 3) int64 ``keys``, equal for equal rows and ordered as the rows
    are lexicographically: the rows packed into one integer where their spans allow (numpy's
    unique and sorts over rows are many times slower than over these), else their ranks."""
    if not len(keys):
        return np.zeros(0, np.int64)
    lo = keys.min(axis=0)
    span = keys.max(axis=0) - lo + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:
        return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)
    flat = keys - lo
    return (flat[:, 0] * span[1] + flat[:, 1]) * span[2] + flat[:, 2]


def _row_counts(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of (n, 3) int64 ``keys`` in lexicographic order and the count of each,
    as ``np.unique(keys, axis=0, return_counts=True)`` gives them (about 14 times as fast on a
    chunk of a million points)."""
    _, first, counts = np.unique(_row_ids(keys), return_index=True, return_counts=True)
    return keys[first], counts


@dataclass
class StreamResult:
    """What :func:`detect_file` found and did."""

    cracks: list
    params: DetectionParams
    n_points: int
    n_nonfinite: int
    n_blocks: int
    side_m: float
    timings: dict = field(default_factory=dict)


def _by_key(keys: np.ndarray):
    """(key, rows) for each distinct row of (N, 3) int ``keys`` in lexicographic order, rows in
    increasing order."""
    ids = _row_ids(keys)
    order = np.argsort(ids, kind="stable")
    ids = ids[order]
    cuts = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    for rows in np.split(order, cuts):
        if rows.size:
            yield tuple(int(v) for v in keys[rows[0]]), rows


def append_raw(path: Path, values: np.ndarray) -> None:
    """Add ``values``' bytes (C order) to the end of the file ``path`` (made if missing)."""
    with open(path, "ab") as f:
        np.ascontiguousarray(values).tofile(f)


class _Buckets:
    """Per block, the points of its region in files of a temporary folder, in scan order."""

    COLUMNS = ("index", "xyz", "rgb", "intensity")

    def __init__(self, folder: Path, rgb: bool, intensity: bool) -> None:
        self.folder, self.rgb, self.intensity = folder, rgb, intensity
        self.blocks: dict[tuple, int] = {}

    def _path(self, block: tuple, column: str) -> Path:
        return self.folder / f"{block[0]}_{block[1]}_{block[2]}.{column}"

    def add(self, block_keys: np.ndarray, index: np.ndarray, cloud: PointCloud) -> None:
        for block, part in _by_key(block_keys):
            self.blocks[block] = self.blocks.get(block, 0) + part.size
            columns = {"index": index[part], "xyz": cloud.xyz[part]}
            if self.rgb:
                columns["rgb"] = cloud.rgb[part]
            if self.intensity:
                columns["intensity"] = cloud.intensity[part]
            for name, values in columns.items():
                append_raw(self._path(block, name), values)

    def load(self, block: tuple) -> tuple[np.ndarray, PointCloud]:
        """Scan indices and the cloud of the points of ``block``'s region; files removed."""
        read = {}
        for name, dtype in (("index", np.int64), ("xyz", np.float64), ("rgb", np.uint8),
                            ("intensity", np.float32)):  # fmt: skip
            path = self._path(block, name)
            if path.exists():
                read[name] = np.fromfile(path, dtype=dtype)
                path.unlink()
        cloud = PointCloud(
            xyz=read["xyz"].reshape(-1, 3),
            rgb=read["rgb"].reshape(-1, 3) if "rgb" in read else None,
            intensity=read.get("intensity"),
        )
        return read["index"], cloud


def run_block(
    cloud: PointCloud,
    core: np.ndarray,
    bundle: ModelBundle,
    params: DetectionParams,
    context,
    batch_size: int,
    device: str,
    threads: int | None = None,
) -> tuple[np.ndarray, object, dict]:
    """The probabilities of the ``core`` points of one block's region ``cloud``, the block's
    feature range counts and its timings (runs on a Dask worker as well)."""
    import torch

    from pointcrack3d.detect import predict_cloud, resolve_device

    if threads:
        torch.set_num_threads(threads)
    timings: dict[str, float] = {}
    probs = predict_cloud(
        cloud,
        bundle,
        stride=params.stride,
        n_points=params.n_points,
        batch_size=batch_size,
        device=resolve_device(device),
        timings=timings,
        block=context,
    )
    core_probs = probs[core]
    if np.isnan(core_probs).any():  # pragma: no cover - every core point lies in a tile
        raise RuntimeError("a core point of a block was covered by no tile")
    return core_probs, context.check, timings


def dask_client(address: str | None, workers: int | None):
    """A dask.distributed client: of the scheduler at ``address``, or of a local cluster of
    ``workers`` processes with one thread each; None when neither is given."""
    if not address and not workers:
        return None
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        from pointcrack3d.errors import MissingDependencyError

        raise MissingDependencyError("dask.distributed", "dask") from None
    if address:
        try:
            return Client(address, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"--dask {address}: cannot reach the scheduler ({exc})") from None
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"--workers must be a whole number >= 1, got {workers!r}")
    import os

    environ = dict(os.environ)
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=None)  # fmt: skip
    # Starting the workers sets OMP_NUM_THREADS=1 and the like in this process's environment
    # too; put it back, so that what this process runs or starts afterwards is not changed.
    os.environ.clear()
    os.environ.update(environ)
    return Client(cluster)


def detect_file(
    path: str | Path,
    bundle: ModelBundle,
    config: DetectConfig,
    outputs: dict[str, Path],
    *,
    memory_limit: int = DEFAULT_MEMORY_LIMIT,
    block_size: float | None = None,
    client=None,
    overwrite: bool = False,
    progress: bool = False,
    mapping: dict | None = None,
    output_format: str | None = None,
) -> StreamResult:
    """Detect the scan at ``path`` block by block and write ``outputs`` (module docstring).

    Args:
        memory_limit: Bytes the process may use; sets the block side unless ``block_size``.
        block_size: Block side in metres (rounded to whole tile strides).
        client: A dask.distributed client to run the blocks on (None: this process).
        mapping: Field choices for reading (as :func:`~pointcrack3d.io.read_cloud`).

    Raises:
        ConfigError: ``memory_limit`` is below what one block of one tile needs.
    """
    from pointcrack3d.cluster_blocks import BYTES_PER_CANDIDATE, CandidateStore
    from pointcrack3d.detect import BlockContext, detection_params, with_descriptor_spacing
    from pointcrack3d.features import (
        NEIGHBOURHOOD_FEATURES,
        ROBUST_SAMPLE,
        FeatureNormalizer,
        RangeCheck,
        channels,
        missing_feature,
        robust_stats,
    )
    from pointcrack3d.io._common import refuse_nonfinite_las
    from pointcrack3d.io.chunks import CHUNK_POINTS, ChunkReader, ChunkWriter
    from pointcrack3d.io.las import LasSummary
    from pointcrack3d.io.traces import write_dxf, write_geojson
    from pointcrack3d.measure import SurfaceCells, write_crack_table

    if getattr(bundle.model, "pointwise", False):
        raise ConfigError("detection by blocks runs network models; a baseline runs whole scans")
    clock = {"read": 0.0, "tile": 0.0, "network": 0.0, "merge": 0.0, "cluster": 0.0,
             "measure": 0.0, "write": 0.0}  # fmt: skip
    params = detection_params(config, bundle)
    bundle = with_descriptor_spacing(bundle, config.descriptor_spacing)
    s = float(params.stride or bundle.tile.stride)
    d = float(bundle.tile.size)
    reach = max(int(math.ceil(d / s - 1e-9)), 1)
    features = tuple(bundle.features or ())
    near = any(name in NEIGHBOURHOOD_FEATURES for name in features)
    halo = int(math.ceil(DESCRIPTOR_HALO / s)) if near else 0
    spare = memory_limit - BASE_BYTES
    chunk_points = int(min(CHUNK_POINTS, max(10_000, spare // 2 // 200))) if spare > 0 else 10_000

    t0 = time.perf_counter()
    mapping = dict(mapping or {})
    reader = ChunkReader(path, chunk_points, **mapping)
    found = survey(reader, s)
    if found.n_finite == 0:
        raise BadInputError(path, "the cloud has no points with finite xyz")
    out_fmt = output_format or Path(outputs["cloud"]).suffix.lstrip(".")
    if out_fmt.lower() in ("las", "laz"):
        refuse_nonfinite_las(outputs["cloud"], found.n - found.n_finite)
    anchor = np.floor(found.lo / s) * s
    axis = int(np.argmax(found.hi - found.lo))
    grid = BlockGrid(anchor, s, 1, reach, halo)
    shift = np.round(anchor / s).astype(np.int64)
    counts = {tuple(np.array(k) - shift): v for k, v in found.cubes.items()}
    _, worst_one = _worst(counts, grid)
    per_point = BLOCK_BYTES_PER_POINT + _contrast_bytes(features)
    need = BASE_BYTES + per_point * worst_one
    if block_size is None:
        if memory_limit < need:
            raise ConfigError(
                f"--memory-limit {_size(memory_limit)} is below what one block of one tile needs "
                f"here (about {_size(need)}: {_size(BASE_BYTES)} for the model and "
                f"{worst_one:,} points); give at least {_size(need * 1.2)}"
            )
        budget = (memory_limit - BASE_BYTES) // per_point
        side = plan_side(counts, grid, max(budget, worst_one))
        if client is not None:  # enough blocks to keep every worker busy
            n_workers = max(1, len(client.scheduler_info().get("workers", {})))
            while side > 1 and _n_blocks(counts, side) < 2 * n_workers:
                side = max(1, side // 2)
    else:
        if not (math.isfinite(block_size) and block_size > 0):
            raise ConfigError(f"--block-size must be > 0 metres, got {block_size!r}")
        side = max(1, int(round(block_size / s)))
    grid = BlockGrid(anchor, s, side, reach, halo)
    copies = math.ceil(1 + 2 * grid.ext / side) ** 3  # most blocks a point's region is in
    clock["read"] += time.perf_counter() - t0

    needed = channels(features)
    need_rgb, need_intensity = "rgb" in needed, "intensity" in needed
    folder = Path(outputs["cloud"]).parent
    folder.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=".pointcrack3d-blocks-", dir=folder))
    try:
        t0 = time.perf_counter()
        buckets = _Buckets(scratch, need_rgb, need_intensity)
        step = max(1, found.n_finite // ROBUST_SAMPLE)
        samples: dict[str, list] = {"rgb": [], "intensity": []}
        summary = LasSummary()
        done = finite_done = 0
        for chunk in reader:
            finite = np.isfinite(chunk.xyz).all(axis=1)
            index = done + np.flatnonzero(finite)
            part = chunk.subset(finite)
            summary.update(part)
            for name in ("rgb", "intensity"):
                values = getattr(part, name)
                if name in needed and values is None:
                    raise missing_feature(path, name)
                if values is not None and name in needed:
                    at = np.flatnonzero((finite_done + np.arange(len(part))) % step == 0)
                    samples[name].append(np.asarray(values[at]).reshape(len(at), -1))
            # a point goes to up to `copies` blocks: bucket a slice at a time, so the (point,
            # block) pairs take no more memory than the chunk itself
            piece = max(1, chunk_points // copies)
            for lo in range(0, len(part), piece):
                point, block = grid.regions(grid.cubes(part.xyz[lo : lo + piece]))
                buckets.add(block, index[lo + point], part.subset(lo + point))
            done += len(chunk)
            finite_done += len(part)
        stats = {k: robust_stats(np.concatenate(v), sample=0) for k, v in samples.items() if v}
        clock["read"] += time.perf_counter() - t0

        normalizer = FeatureNormalizer.from_dict(bundle.normalizer) if features else None
        check = RangeCheck(normalizer, features) if features else None
        probs = np.lib.format.open_memmap(scratch / "probs.npy", mode="w+", dtype=np.float32,
                                          shape=(found.n,))  # fmt: skip
        probs[:] = np.nan
        candidates = CandidateStore(scratch / "candidates", params)
        blocks = sorted(buckets.blocks)
        futures = None
        if client is not None:
            remote_bundle = client.scatter(bundle, broadcast=True)

        def job(block):
            t1 = time.perf_counter()
            index, cloud = buckets.load(block)
            core = (np.floor_divide(grid.cubes(cloud.xyz), side) == np.array(block)).all(axis=1)
            context = BlockContext(
                anchor=anchor, cubes=grid.tile_box(np.array(block)), origin=found.lo,
                scan_stats=stats, axis=axis,
                check=RangeCheck(normalizer, features) if features else None,
            )  # fmt: skip
            clock["read"] += time.perf_counter() - t1
            return index[core], cloud, core, context

        def take(block, index, cloud_xyz, core_probs, block_check, timings):
            probs[index] = core_probs
            hit = core_probs >= params.threshold
            t1 = time.perf_counter()
            lo = anchor + np.array(block) * side * s
            candidates.add(index[hit], cloud_xyz[hit], core_probs[hit], lo, lo + side * s)
            clock["cluster"] += time.perf_counter() - t1
            if check is not None and block_check is not None:
                check.merge(block_check)
            for key, value in timings.items():
                clock[key] = clock.get(key, 0.0) + value

        from tqdm import tqdm

        bar = tqdm(total=len(blocks), desc="blocks", unit="block", disable=not progress,
                   leave=False)  # fmt: skip
        if client is None:
            for block in blocks:
                index, cloud, core, context = job(block)
                if not core.any():
                    bar.update(1)
                    continue
                result = run_block(cloud, core, bundle, params, context, config.batch_size,
                                   config.device)  # fmt: skip
                take(block, index, cloud.xyz[core], *result)
                bar.update(1)
        else:
            from dask.distributed import as_completed

            pending, futures = list(blocks), {}
            limit = 2 * max(1, len(client.scheduler_info().get("workers", {})))
            running = as_completed()
            while pending or futures:
                while pending and len(futures) < limit:
                    block = pending.pop(0)
                    index, cloud, core, context = job(block)
                    if not core.any():
                        bar.update(1)
                        continue
                    fut = client.submit(run_block, cloud, core, remote_bundle, params, context,
                                        config.batch_size, "cpu", 1, pure=False)  # fmt: skip
                    futures[fut] = (block, index, cloud.xyz[core])
                    running.add(fut)
                if not futures:
                    break
                fut = next(running)
                block, index, xyz = futures.pop(fut)
                take(block, index, xyz, *fut.result())
                bar.update(1)
        bar.close()
        if check is not None:
            import warnings

            for message in check.messages():
                warnings.warn(f"{path}: {message}", RuntimeWarning, stacklevel=2)

        t0 = time.perf_counter()
        # the crack points only, in scan order: a batch of whole components at a time
        batch = max(1, (memory_limit - BASE_BYTES) // 4 // BYTES_PER_CANDIDATE)
        cand_index, cand_xyz, cand_prob, crack_ids = candidates.cluster(batch)
        clock["cluster"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        cells = SurfaceCells(cand_xyz)
        writer = ChunkWriter(outputs["cloud"], found.n, summary, overwrite=overwrite,
                             format=output_format)  # fmt: skip
        store = _SurfaceStore(scratch)
        done = 0
        try:
            for chunk in reader:
                n = len(chunk)
                chunk_probs = np.array(probs[done : done + n])
                chunk_ids = np.zeros(n, np.int32)
                lo, hi = np.searchsorted(cand_index, [done, done + n])
                chunk_ids[cand_index[lo:hi] - done] = crack_ids[lo:hi]
                writer.write(chunk.with_fields(crack_prob=chunk_probs, crack_id=chunk_ids))
                finite = np.isfinite(chunk.xyz).all(axis=1)
                pick = finite & (chunk_ids == 0)
                pick[pick] = cells.near(chunk.xyz[pick])
                store.add(chunk.xyz[pick])
                done += n
            writer.close()
        except BaseException:
            writer.abort()
            raise
        clock["write"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        cracks = measure_by_region(cand_xyz, crack_ids, cand_prob, store)
        clock["measure"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        write_crack_table(cracks, outputs["csv"], outputs["json"], overwrite=overwrite)
        if "geojson" in outputs:
            write_geojson(cracks, outputs["geojson"], overwrite=overwrite)
        if "dxf" in outputs:
            write_dxf(cracks, outputs["dxf"], overwrite=overwrite)
        clock["write"] += time.perf_counter() - t0
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return StreamResult(cracks, params, found.n, found.n - found.n_finite, len(blocks),
                        side * s, clock)  # fmt: skip


class _SurfaceStore:
    """The surface points near the cracks, in files of a folder by cells of :attr:`CELL`
    metres, each with the hash of its coordinates (its key: the planes' sample is by key)."""

    CELL = 1.0
    KEEP = 4  # cells held in memory at once

    def __init__(self, folder: Path) -> None:
        self.folder, self.count = folder, 0
        self.low = np.full(3, np.inf)
        self.cells: set[tuple] = set()
        self._cache: dict[tuple, np.ndarray] = {}
        self._lock = threading.Lock()  # cracks are measured in threads

    def _path(self, key: tuple, what: str) -> Path:
        return self.folder / f"surface_{key[0]}_{key[1]}_{key[2]}.{what}"

    def add(self, xyz: np.ndarray) -> None:
        """Add surface points."""
        from pointcrack3d.sampling import coordinate_hashes

        if not len(xyz):
            return
        hashes = coordinate_hashes(xyz)
        self.count += len(xyz)
        self.low = np.minimum(self.low, xyz.min(axis=0))
        for key, part in _by_key(np.floor(xyz / self.CELL).astype(np.int64)):
            self.cells.add(key)
            append_raw(self._path(key, "key"), hashes[part])
            append_raw(self._path(key, "xyz"), xyz[part])

    def _load(self, key: tuple) -> np.ndarray:
        with self._lock:
            if key not in self._cache:
                if len(self._cache) >= self.KEEP:
                    self._cache.pop(next(iter(self._cache)))
                self._cache[key] = np.fromfile(self._path(key, "xyz"), np.float64).reshape(-1, 3)
            return self._cache[key]

    def box(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The points within ``[lo, hi]``, in no set order (the lips do not depend on it)."""
        k0 = np.floor(lo / self.CELL).astype(np.int64)
        k1 = np.floor(hi / self.CELL).astype(np.int64)
        pts = []
        for key in self.cells:
            if all(k0[a] <= key[a] <= k1[a] for a in range(3)):
                p = self._load(key)
                pts.append(p[((p >= lo) & (p <= hi)).all(axis=1)])
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def take(self, bound: np.uint64 | None) -> np.ndarray:
        """The points whose keys lie below ``bound`` (None: all), in the order of their keys
        (:func:`~pointcrack3d.measure.in_key_order`, a cell at a time)."""
        from pointcrack3d.measure import in_key_order

        hashes, pts = [], []
        for key in sorted(self.cells):
            o = np.fromfile(self._path(key, "key"), dtype=np.uint64)
            keep = np.ones(o.size, bool) if bound is None else o < bound
            hashes.append(o[keep])
            pts.append(np.fromfile(self._path(key, "xyz"), dtype=np.float64).reshape(-1, 3)[keep])
        if not hashes:
            return np.zeros((0, 3))
        return in_key_order(np.concatenate(pts), np.concatenate(hashes))


def measure_by_region(
    cand_xyz: np.ndarray,
    crack_ids: np.ndarray,
    cand_prob: np.ndarray,
    store: _SurfaceStore,
    threads: int | None = None,
) -> list:
    """:func:`~pointcrack3d.measure.measure_cracks` of the crack points with the
    surface of ``store``, each crack with only the surface and crack points around it: the
    same rows, in memory that holds one crack's surroundings per thread (``threads``: None =
    one per core), not the whole surface."""
    from pointcrack3d.measure import (
        LIP_CELL,
        LIP_REACH,
        SurfaceCells,
        _measure_one,
        _Surroundings,
        crack_points,
        crack_runs,
        map_cracks,
        plane_bound,
    )

    cracked = crack_points(cand_xyz, crack_ids)  # as measure_cracks takes them
    cx, cid = cand_xyz[cracked], crack_ids[cracked]
    cp = np.asarray(cand_prob[cracked], dtype=np.float64)
    if not cx.shape[0]:
        return []
    env = _Surroundings(LIP_REACH)
    env.set_planes(store.take(plane_bound(store.count)))
    low = np.minimum(store.low, cx.min(axis=0))
    margin = (math.ceil(LIP_REACH * math.sqrt(2.0) / LIP_CELL) + 1) * LIP_CELL
    by_cell = dict(_by_key(np.floor(cx / store.CELL).astype(np.int64)))

    def one(job: tuple[int, np.ndarray]):
        c, idx = job
        pts = cx[idx]
        lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
        k0, k1 = np.floor(lo / store.CELL), np.floor(hi / store.CELL)
        near = [v for k, v in by_cell.items() if all(k0[a] <= k[a] <= k1[a] for a in range(3))]
        near = np.sort(np.concatenate(near))
        # the points within `margin` of the crack's (a band along it, not its whole box)
        band = SurfaceCells(pts, margin)
        near = near[band.near(cx[near])]
        surface = store.box(lo, hi)
        surface = surface[band.near(surface)]
        mine = copy.copy(env)  # the planes shared, the lips this crack's own
        mine.set_lips(surface, cx[near], cid[near], low=low, any_surface=store.count > 0)
        return _measure_one(int(c), pts, cp[idx], mine)

    jobs = crack_runs(cid)
    # No more crack points in measurement at once than the largest crack has, so that the
    # peak stays that of measuring the largest alone; the largest go last.
    budget = _Budget(max(idx.size for _, idx in jobs))

    def within_budget(job: tuple[int, np.ndarray]):
        with budget.hold(job[1].size):
            return one(job)

    return map_cracks(within_budget, jobs, threads, largest_first=False)


class _Budget:
    """A count of units (crack points) that holders take from and give back, waiting while
    too few are left."""

    def __init__(self, units: int) -> None:
        self.left = units
        self._cond = threading.Condition()

    @contextlib.contextmanager
    def hold(self, units: int):
        with self._cond:
            self._cond.wait_for(lambda: self.left >= units)
            self.left -= units
        try:
            yield
        finally:
            with self._cond:
                self.left += units
                self._cond.notify_all()


def _worst(counts: dict, grid: BlockGrid) -> tuple[int, int]:
    """The number of blocks and the most points in one block's region."""
    cubes = np.array(list(counts), np.int64).reshape(-1, 3)
    weight = np.array(list(counts.values()), np.int64)
    point, block = grid.regions(cubes)
    _, inverse = np.unique(block, axis=0, return_inverse=True)
    per = np.bincount(inverse.reshape(-1), weights=weight[point])
    return len(per), int(per.max(initial=0))


def _n_blocks(counts: dict, side: int) -> int:
    cubes = np.array(list(counts), np.int64).reshape(-1, 3)
    return len(np.unique(np.floor_divide(cubes, side), axis=0))


def _contrast_bytes(features) -> int:
    from pointcrack3d.features import CONTRAST_FEATURES

    return CONTRAST_BYTES_PER_POINT if any(f in CONTRAST_FEATURES for f in features) else 0


def estimated_whole_bytes(n_points: int, features=()) -> int:
    """Peak memory of a whole-scan run of ``n_points`` points by a model reading ``features``
    (measured constants)."""
    return BASE_BYTES + (WHOLE_BYTES_PER_POINT + _contrast_bytes(features)) * int(n_points)
