"""Benchmark: seeded growth (``cluster_cracks(seed_threshold=...)``) against plain single linkage.

Same seeded crack-like points as ``benchmarks/cluster.py``; each point gets a crack probability
drawn uniformly from [0.5, 1), so with Δ_H = 0.5 and Δ_S = 0.75 half the points are seeds and
the growth reaches every other one. Reference: ``cluster_cracks`` without Δ_S (the paper's single
linkage) on the same points, in the same process. Times are medians of repeats.

    python benchmarks/seeded.py                        # 200 k and 2 M points
    python benchmarks/seeded.py --points 20000         # quick run
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from cluster import crack_points

from pointcrack3d.cluster import cluster_cracks
from pointcrack3d.config import DetectionParams


def _time(repeats: int, xyz, probs, *values, **named) -> tuple[float, np.ndarray]:
    """Median seconds of ``cluster_cracks`` with ``DetectionParams(*values, **named)`` and its
    result."""
    times, out = [], None
    params = DetectionParams(*values, **named)
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = cluster_cracks(xyz, probs, params)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[200_000, 2_000_000])
    ap.add_argument("--radius", type=float, default=0.04)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    _time(1, np.zeros((3, 3)), np.ones(3), 0.5, 0.1, 1, seed_threshold=0.75)  # compile
    rows = []
    for n in args.points:
        xyz = crack_points(n)
        probs = np.random.default_rng(1).uniform(0.5, 1.0, len(xyz)).astype(np.float32)
        plain_t, plain = _time(args.repeats, xyz, probs, 0.5, args.radius)
        seed_t, seeded = _time(args.repeats, xyz, probs, 0.5, args.radius, seed_threshold=0.75)
        rows.append((len(xyz), int(plain.max()), int(seeded.max()), plain_t, seed_t))

    print(
        f"\nradius {args.radius} m, Δ_H 0.5, Δ_S 0.75, medians of {args.repeats}; "
        "reference: cluster_cracks without Δ_S"
    )
    print_table(rows, "seeded")


def print_table(rows: list[tuple[int, int, int, float, float]], label: str) -> None:
    """Rows of (points, plain cracks, LABEL cracks, plain s, LABEL s), with the time ratio."""
    w = len(f"{label} cracks")
    head = (
        f"{'points':>9} | {'plain cracks':>12} {'plain s':>8} | "
        f"{label + ' cracks':>{w}} {label + ' s':>8} | {'time ratio':>10}"
    )
    print(head)
    print("-" * len(head))
    for n, kp, ks, pt, st in rows:
        print(f"{n:9d} | {kp:12d} {pt:8.3f} | {ks:{w}d} {st:8.3f} | {st / pt:9.2f}x")


if __name__ == "__main__":
    main()
