"""Time simulated scans of 50 k / 1 M (/ 10 M) points against numpy drawing as many random points.

Usage: python benchmarks/synthetic.py [--points 50000 1000000 10000000] [--repeats 3]

Reference (same process): ``rng.random((N, 3))`` plus ``rng.integers(0, 256, (N, 3))`` for the
same N, i.e. the cost of merely making N random coloured points. Prints medians of repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from pointcrack3d.synth import make_scene


def scene_for(n: int, seed: int):
    if n <= 60_000:
        return make_scene("tiny", seed)
    if n >= 5_000_000:
        return make_scene("benchmark", seed)
    spacing = 0.0035 * (5.3e5 / n) ** 0.5  # the train preset gives ~0.53 M points
    return make_scene("train", seed, spacing=spacing, cell=min(0.0025, 0.75 * spacing))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[50_000, 1_000_000])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    make_scene("tiny", 0)  # compile the numba kernels outside the timings
    print(f"{'target':>10} {'points':>10} {'synth s':>9} {'Mpts/s':>7} {'ref s':>8} {'ratio':>8}")
    for n in args.points:
        times, ref, got = [], [], 0
        for k in range(args.repeats):
            t = time.perf_counter()
            scene = scene_for(n, k)
            times.append(time.perf_counter() - t)
            got = len(scene.cloud)
            del scene
            rng = np.random.default_rng(k)
            t = time.perf_counter()
            rng.random((got, 3))
            rng.integers(0, 256, (got, 3))
            ref.append(time.perf_counter() - t)
        ts, tr = statistics.median(times), statistics.median(ref)
        print(f"{n:>10} {got:>10} {ts:>9.2f} {got / ts / 1e6:>7.2f} {tr:>8.3f} {ts / tr:>8.0f}")


if __name__ == "__main__":
    main()
