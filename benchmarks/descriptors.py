"""Benchmark: the "local" shape descriptors against a vectorised numpy reference.

Reference ("numpy"): pykdtree neighbours, then batched covariances (einsum), np.linalg.eigh and
np.median over chunks of points, all in numpy. Against it: ``local_descriptors`` (the numba
kernel) on every point, and ``LocalShape.at`` on only the points detection feeds the network
(the samples of 0.5 m tiles of 1024 points), which is what ``detect`` computes. Same seeded
rough surface for all; times are medians of repeats; the columns are checked to agree.

    python benchmarks/descriptors.py                   # 1 M points
    python benchmarks/descriptors.py --points 200000   # quick run
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from pykdtree.kdtree import KDTree

from pointcrack3d.config import TileConfig
from pointcrack3d.features import (
    DENSITY_CLIP,
    DENSITY_K,
    DENSITY_NEIGHBOURS,
    SCALES,
    SPACING_FLOOR,
    LocalShape,
    local_descriptors,
)
from pointcrack3d.tiling import iter_tiles


def rough_surface(n: int, seed: int = 0) -> np.ndarray:
    """About n points of a rough, gently curved surface at ~3.5 mm spacing."""
    rng = np.random.default_rng(seed)
    side = np.sqrt(n) * 0.0035
    xy = rng.uniform(0, side, (n, 2))
    z = 0.05 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1]) + rng.normal(0, 0.001, n)
    return np.column_stack([xy, z]) + [512000.0, 7010000.0, 100.0]


def numpy_reference(xyz: np.ndarray, chunk: int = 65536) -> np.ndarray:
    local = xyz - xyz.min(axis=0)
    tree = KDTree(local)
    d8, _ = tree.query(local, k=DENSITY_K + 1)
    log_d8 = np.log(np.maximum(d8[:, -1], SPACING_FLOOR))
    out = np.zeros((len(xyz), 3 * len(SCALES) + 1))
    for lo in range(0, len(xyz), chunk):
        pts = local[lo : lo + chunk]
        _, idx = tree.query(pts, k=max(max(SCALES), DENSITY_NEIGHBOURS))
        idx = idx.astype(np.int64)
        for s, k in enumerate(SCALES):
            nb = local[idx[:, :k]]
            centre = nb.mean(axis=1)
            dev = nb - centre[:, None]
            evals, evecs = np.linalg.eigh(np.einsum("mki,mkj->mij", dev, dev) / k)
            total = evals.sum(axis=1)
            out[lo : lo + chunk, 3 * s] = evals[:, 0] / total
            out[lo : lo + chunk, 3 * s + 1] = (evals[:, 2] - evals[:, 1]) / evals[:, 2]
            off = np.abs(np.einsum("mi,mi->m", pts - centre, evecs[:, :, 0]))
            out[lo : lo + chunk, 3 * s + 2] = off / np.sqrt(total)
        rel = log_d8[lo : lo + chunk] - np.median(log_d8[idx[:, :DENSITY_NEIGHBOURS]], axis=1)
        out[lo : lo + chunk, -1] = np.clip(rel, -DENSITY_CLIP, DENSITY_CLIP)
    return out.astype(np.float32)


def _median_time(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    xyz = rough_surface(args.points)
    local_descriptors(xyz[:2000])  # load the compiled kernel
    samples = np.concatenate(
        [t.sample for t in iter_tiles(xyz, TileConfig(size=0.5, n_points=1024), rng=0)]
    )
    t_ref, ref = _median_time(lambda: numpy_reference(xyz), args.repeats)
    t_all, full = _median_time(lambda: local_descriptors(xyz), args.repeats)
    t_at, part = _median_time(lambda: LocalShape(xyz).at(samples), args.repeats)
    diff = max(float(np.abs(full - ref).max()), float(np.abs(part - full[samples]).max()))
    print(f"{len(xyz):,} points, {samples.size:,} tile samples; max column difference {diff:.1e}")
    print(f"{'method':<28}{'points':>12}{'seconds':>10}{'M pts/s':>10}{'vs numpy':>10}")
    rows = [
        ("numpy reference, all", len(xyz), t_ref),
        ("local_descriptors, all", len(xyz), t_all),
        ("LocalShape.at, samples", samples.size, t_at),
    ]
    for name, n, t in rows:
        print(f"{name:<28}{n:>12,}{t:>10.2f}{n / t / 1e6:>10.3f}{t_ref / t:>9.1f}x")


if __name__ == "__main__":
    main()
