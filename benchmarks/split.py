"""Benchmark: trace splitting (``cluster_cracks(split_angle=...)``) against clustering alone.

Same crack-like points as ``benchmarks/cluster.py`` (curved strips 1–10 cm wide, some crossing
others), every point a crack point. Reference: ``cluster_cracks`` without splitting on the same
points, in the same process. Times are medians of repeats.

    python benchmarks/split.py                         # 200 k and 2 M points
    python benchmarks/split.py --points 20000          # quick run
"""

from __future__ import annotations

import argparse

import numpy as np
from cluster import crack_points
from seeded import _time, print_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[200_000, 2_000_000])
    ap.add_argument("--radius", type=float, default=0.02)
    ap.add_argument("--angle", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    _time(1, np.random.default_rng(0).random((50, 3)), np.ones(50), 0.5, 0.5, 1, split_angle=30)
    rows = []
    for n in args.points:
        xyz = crack_points(n)
        probs = np.ones(len(xyz), dtype=np.float32)
        plain_t, plain = _time(args.repeats, xyz, probs, 0.5, args.radius, 5)
        split_t, split = _time(
            args.repeats, xyz, probs, 0.5, args.radius, 5, split_angle=args.angle
        )
        rows.append((len(xyz), int(plain.max()), int(split.max()), plain_t, split_t))

    print(
        f"\nradius {args.radius} m, Δ_n 5, split angle {args.angle:g}°, medians of "
        f"{args.repeats}; reference: cluster_cracks without splitting"
    )
    print_table(rows, "split")


if __name__ == "__main__":
    main()
