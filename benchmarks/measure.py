"""Benchmark: crack widths measured lip to lip against widths of the crack points alone.

Measures the true cracks of seeded simulated scans (the ``train`` preset: a cliff and a tunnel,
15 cracks each) with ``measure_cracks`` as ``evaluate`` does, at the default ``lip_reach``
(widths counted to the lips) and at ``lip_reach=0`` (the crack points alone: the reference),
in the same process. Times are medians of repeats; the agreement columns give the share of
cracks whose max width is within 25 % or 5 mm of the simulator's.

    python benchmarks/measure.py                       # seeds 11 (cliff) and 12 (tunnel)
    python benchmarks/measure.py --seeds 11 --repeats 1
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from pointcrack3d.measure import LIP_REACH, measure_cracks, surface_near
from pointcrack3d.synth import make_scene


def _timed(repeats: int, xyz, ids, surface, reach) -> tuple[float, list]:
    times, rows = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rows = measure_cracks(xyz, ids, surface_xyz=surface, lip_reach=reach)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), rows


def _agreement(rows, truth: dict[int, float]) -> float:
    ok = [abs(r.width_max_m - truth[r.id]) <= max(0.25 * truth[r.id], 0.005) for r in rows]
    return float(np.mean(ok)) if ok else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    head = (
        f"{'scene':>12} {'points':>8} {'cracks':>6} | {'alone s':>8} {'agree':>6} | "
        f"{'lips s':>8} {'agree':>6} | {'time ratio':>10}"
    )
    print(head)
    print("-" * len(head))
    for seed in args.seeds:
        kind = "cliff" if seed % 2 else "tunnel"
        scene = make_scene("train", seed=seed, kind=kind)
        ids = np.asarray(scene.cloud.instance, dtype=np.int64)
        truth = {c.id: c.width_max_m for c in scene.cracks}
        surface = surface_near(scene.cloud.xyz, ids > 0)
        alone_t, alone = _timed(args.repeats, scene.cloud.xyz, ids, surface, 0.0)
        lips_t, lips = _timed(args.repeats, scene.cloud.xyz, ids, surface, LIP_REACH)
        print(
            f"{kind + ' ' + str(seed):>12} {len(ids):8d} {len(lips):6d} | {alone_t:8.2f} "
            f"{_agreement(alone, truth):6.2f} | {lips_t:8.2f} {_agreement(lips, truth):6.2f} | "
            f"{lips_t / alone_t:9.2f}x"
        )
    print(f"\nmedians of {args.repeats}; reference: lip_reach=0 (widths of the crack points alone)")


if __name__ == "__main__":
    main()
