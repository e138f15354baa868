"""Throughput of tiling + Algorithm 1 sampling against Open3D's ``voxel_down_sample``.

Run ``python benchmarks/tiling.py`` (10 M points) or ``--points 1000000`` for a quick run.
The cloud is a synthetic rough rock face: a wavy sheet sampled on a jittered ~8 mm grid with
2 mm noise (a 10 M-point sheet is about 25 m x 25 m). Timed, as medians of ``--repeats``:

- ``iter_tiles`` consumed to the end (cubes d = 0.5 m, n = 2048, Algorithm 1) at s = d and
  s = d / 2;
- the reference, Open3D's ``voxel_down_sample`` on the same cloud, with a voxel of
  ``d / ceil(sqrt(n))`` (about Algorithm 1's final cell on a surface), conversion excluded;
- the cloud's corners by :func:`pointcrack3d.bounds.bounds` against numpy's ``min(axis=0)``
  and ``max(axis=0)``.

Peak memory is measured with ``tracemalloc`` in one extra run per row (numpy allocations made
by the stage, above the cloud itself; numba's and Open3D's native buffers are not traced), and
the process's ``resource.getrusage`` peak RSS is printed at the end.

The reference needs ``pip install 'pointcrack3d[bench]'`` (open3d-cpu, which needs Debian's
``libusb-1.0-0``); without it the reference column is skipped.
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import time
import tracemalloc

import numba
import numpy as np

from pointcrack3d.bounds import bounds
from pointcrack3d.config import TileConfig
from pointcrack3d.tiling import iter_tiles


def rock_face(n_points: int, seed: int = 0, spacing: float = 0.008) -> np.ndarray:
    """A wavy, rough sheet of about ``n_points`` points at ``spacing`` metres, (N, 3)."""
    gen = np.random.default_rng(seed)
    side = int(math.sqrt(n_points))
    u = (np.arange(side) * spacing).astype(np.float64)
    x = np.repeat(u, side)
    y = np.tile(u, side)
    x += gen.uniform(-0.4, 0.4, x.size) * spacing
    y += gen.uniform(-0.4, 0.4, y.size) * spacing
    z = 0.3 * np.sin(x / 2.0) + 0.2 * np.cos(y / 3.0) + 0.05 * np.sin(3 * x + 2 * y)
    z += gen.normal(0, 0.002, x.size)
    return np.column_stack([x + 512_000.0, y + 7_000_000.0, z + 40.0])


def run_tiles(xyz: np.ndarray, config: TileConfig, stride: float) -> int:
    tiles = 0
    for _tile in iter_tiles(xyz, config, rng=0, stride=stride):
        tiles += 1
    return tiles


def timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def traced_peak(fn) -> float:
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    fn()
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    return peak / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--size", type=float, default=0.5)
    parser.add_argument("--n", type=int, default=2048)
    parser.add_argument("--no-memory", action="store_true", help="skip the tracemalloc runs")
    args = parser.parse_args()

    xyz = rock_face(args.points)
    n_pts = len(xyz)
    d = args.size
    config = TileConfig(size=d, n_points=args.n, stride=d)
    run_tiles(rock_face(20_000, seed=1), config, d / 2)  # compile numba outside the timings

    rows = []
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
        print("open3d not installed: reference column skipped (pip install 'pointcrack3d[bench]')")
    ref = None
    if o3d is not None:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        voxel = d / math.ceil(math.sqrt(args.n))
        sec, down = timed(lambda: pcd.voxel_down_sample(voxel), args.repeats)
        ref = sec
        rows.append(
            (f"open3d voxel_down_sample {voxel * 1000:.1f} mm", sec, None, len(down.points))
        )
        del pcd, down

    for label, stride in [("s = d", d), ("s = d/2", d / 2)]:
        sec, tiles = timed(lambda s=stride: run_tiles(xyz, config, s), args.repeats)
        peak = None if args.no_memory else traced_peak(lambda s=stride: run_tiles(xyz, config, s))
        rows.append((f"iter_tiles + Algorithm 1, {label}", sec, peak, tiles))

    print(
        f"\n{n_pts:,} points, d = {d} m, n = {args.n}, median of {args.repeats}, "
        f"numba threads = {numba.get_num_threads()}"
    )
    head = (
        f"{'method':<40} {'seconds':>8} {'Mpts/s':>8} {'vs open3d':>10} {'peak MB':>8} {'out':>9}"
    )
    print(head)
    print("-" * len(head))
    for name, sec, peak, out in rows:
        ratio = f"{ref / sec:.2f}" if ref else "-"
        mem = f"{peak:.0f}" if peak is not None else "-"
        print(f"{name:<40} {sec:8.2f} {n_pts / sec / 1e6:8.2f} {ratio:>10} {mem:>8} {out:>9,}")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"\npeak RSS of the process (getrusage): {rss:.0f} MB; "
        f"cloud itself {xyz.nbytes / 2**20:.0f} MB"
    )
    print("'vs open3d' = open3d seconds / method seconds (throughput ratio, higher is faster)")
    print("'out' = tiles yielded, or points kept by open3d")
    # The cloud's corners, which tiling and the stages after it take first: against numpy's
    # reductions along the first axis, in the same process.
    bounds(xyz[:10])
    numpy_s = timed(lambda: (xyz.min(axis=0), xyz.max(axis=0)), args.repeats)[0]
    bounds_s = timed(lambda: bounds(xyz), args.repeats)[0]
    print(f"corners: numpy min + max {numpy_s:.3f} s, bounds {bounds_s:.3f} s "
          f"({numpy_s / bounds_s:.2f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
