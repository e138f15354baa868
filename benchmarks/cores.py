"""Benchmark: core splitting (``cluster_cracks(core_step=...)``) against seeded growth alone.

Same crack-like points as ``benchmarks/cluster.py`` (curved strips 1–10 cm wide, some crossing
others). Their crack probabilities rise and fall along the strips, from 0.45 to 0.95 about every
8 cm, so that each crack has ridges for core splitting to find. Reference: ``cluster_cracks``
with the same Δ_H 0.45 and Δ_S 0.5 but no core splitting, on the same points, in the same
process. Times are medians of repeats.

    python benchmarks/cores.py                         # 200 k and 2 M points
    python benchmarks/cores.py --points 20000          # quick run
"""

from __future__ import annotations

import argparse

import numpy as np
from cluster import crack_points
from seeded import _time, print_table

from pointcrack3d.cluster import cluster_cracks


def ridged_probs(xyz: np.ndarray) -> np.ndarray:
    """Crack probabilities between 0.45 and 0.95 that rise and fall about every 8 cm."""
    wave = np.sin(xyz[:, 0] * 40.0) * np.sin(xyz[:, 1] * 40.0)
    return (0.7 + 0.25 * wave).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[200_000, 2_000_000])
    ap.add_argument("--radius", type=float, default=0.02)
    ap.add_argument("--step", type=float, default=0.1)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    warm = np.random.default_rng(0).random((50, 3))
    cluster_cracks(warm, ridged_probs(warm), 0.45, 0.5, 1, seed_threshold=0.5, core_step=0.1)
    rows = []
    for n in args.points:
        xyz = crack_points(n)
        probs = ridged_probs(xyz)
        common = (args.repeats, xyz, probs, 0.45, args.radius, 5)
        plain_t, plain = _time(*common, seed_threshold=0.5)
        core_t, cores = _time(*common, seed_threshold=0.5, core_step=args.step)
        rows.append((len(xyz), int(plain.max()), int(cores.max()), plain_t, core_t))

    print(
        f"\nradius {args.radius} m, Δ_H 0.45, Δ_S 0.5, Δ_n 5, core step {args.step:g}, medians "
        f"of {args.repeats}; reference: cluster_cracks with seeded growth alone"
    )
    print_table(rows, "core")


if __name__ == "__main__":
    main()
