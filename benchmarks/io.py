"""Read and write throughput (points/s) per format on a synthetic coloured, labelled scan.

Usage: ``python benchmarks/io.py [--points 5000000] [--repeats 3] [--formats ply,las,...]``.
The reference is the native ``.npz`` format measured in the same process; ratios are
reference time / format time (above 1 is faster than npz). Medians of the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.io import read_cloud, write_cloud


def make_cloud(n: int) -> PointCloud:
    """A survey-coordinate cloud with rgb, intensity, labels and two detection fields."""
    rng = np.random.default_rng(0)
    return PointCloud(
        xyz=rng.uniform(0, 50, (n, 3)) + [5e5, 7e6, 100.0],
        rgb=rng.integers(0, 256, (n, 3), dtype=np.uint8),
        intensity=rng.integers(0, 4096, n).astype(np.float32),
        labels=(rng.random(n) < 0.07).astype(np.int32),
        fields={
            "crack_prob": rng.random(n, dtype=np.float32),
            "crack_id": rng.integers(0, 50, n).astype(np.int32),
        },
    )


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=5_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--formats", default="npz,ply,pcd,las,laz,csv")
    args = parser.parse_args()
    formats = args.formats.split(",")
    if "npz" not in formats:
        formats.insert(0, "npz")
    cloud = make_cloud(args.points)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in formats:
            path = Path(tmp) / f"bench.{fmt}"
            t_write = timed(lambda p=path: write_cloud(cloud, p, overwrite=True), args.repeats)
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                t_read = timed(lambda p=path: read_cloud(p), args.repeats)
            rows.append((fmt, path.stat().st_size, t_write, t_read))
    ref = {r[0]: r for r in rows}["npz"]
    n = args.points
    print(f"{n} points, median of {args.repeats}; ratio = npz time / format time")
    print(f"{'format':<7}{'MB':>9}{'write s':>10}{'write pts/s':>14}{'ratio':>7}"
          f"{'read s':>9}{'read pts/s':>14}{'ratio':>7}")  # fmt: skip
    for fmt, size, tw, tr in rows:
        print(f"{fmt:<7}{size / 1e6:>9.1f}{tw:>10.3f}{n / tw:>14.3g}{ref[2] / tw:>7.2f}"
              f"{tr:>9.3f}{n / tr:>14.3g}{ref[3] / tr:>7.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
