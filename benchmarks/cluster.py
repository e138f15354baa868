"""Benchmark: euclidean_clusters against scikit-learn DBSCAN(min_samples=1) on crack-like points.

Each method runs in a fresh process (so its peak memory can be read from ru_maxrss) on the same
seeded point set: many curved strips ("cracks") 1–10 cm wide sampled at ~7 mm. Times are medians
of repeats; the partitions are checked to be identical. Reference: sklearn DBSCAN, n_jobs=1.

    python benchmarks/cluster.py                       # 200 k and 2 M points
    python benchmarks/cluster.py --points 20000        # quick run
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def crack_points(n: int, seed: int = 0, spacing: float = 0.007) -> np.ndarray:
    """About n points on curved strips, (n, 3), in a region that grows with n."""
    rng = np.random.default_rng(seed)
    per_crack = 2000
    k = max(1, n // per_crack)
    side = 4.0 * np.sqrt(k)  # ~16 m² per crack
    length = rng.uniform(0.5, 3.0, k)
    width = rng.uniform(0.01, 0.10, k)
    count = np.maximum(1, np.round(length * width / spacing**2)).astype(np.int64)
    count = np.maximum(1, np.round(count * n / count.sum())).astype(np.int64)
    owner = np.repeat(np.arange(k), count)
    s = rng.uniform(0, 1, owner.size) * length[owner]
    v = (rng.uniform(0, 1, owner.size) - 0.5) * width[owner]
    angle = rng.uniform(0, 2 * np.pi, k)
    bend = rng.uniform(-0.3, 0.3, k)
    centre = rng.uniform(0, side, (k, 2))
    d = np.column_stack([np.cos(angle), np.sin(angle)])[owner]
    p = np.column_stack([-d[:, 1], d[:, 0]])
    xy = centre[owner] + s[:, None] * d + (v + bend[owner] * s**2)[:, None] * p
    z = 0.3 * np.sin(xy[:, 0]) + rng.normal(0, 0.002, owner.size)
    return np.column_stack([xy + [5e5, 7e6], z + 100.0])


def _current_rss_kb() -> float:
    """Resident memory now, in KiB (Linux /proc), else the peak so far."""
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * resource.getpagesize() / 1024
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _run(method: str, path: str, radius: float, repeats: int, out: str, queue) -> None:
    xyz = np.load(path)
    if method == "euclidean_clusters":
        from pointcrack3d.cluster import euclidean_clusters

        euclidean_clusters(xyz[:100], radius)  # load the compiled kernel

        def fn(a):
            return euclidean_clusters(a, radius)
    else:
        from sklearn.cluster import DBSCAN

        def fn(a):
            return DBSCAN(eps=radius, min_samples=1, n_jobs=1).fit_predict(a)

    base = _current_rss_kb()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        labels = fn(xyz)
        times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    np.save(out, labels)
    queue.put((times, (peak - base) / 1024.0))


def run_in_process(method, path, radius, repeats, out):
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_run, args=(method, path, radius, repeats, out, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    pairs = np.unique(a.astype(np.int64) * (int(b.max()) + 1) + b)
    return pairs.size == np.unique(a).size == np.unique(b).size


def sklearn_bytes(xyz: np.ndarray, radius: float) -> float:
    """Rough bytes sklearn DBSCAN needs for its neighbourhood lists (from a sample)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    sample = xyz[rng.choice(len(xyz), min(2000, len(xyz)), replace=False)]
    counts = cKDTree(xyz).query_ball_point(sample, radius, return_length=True)
    return float(len(xyz) * counts.mean() * 8 * 1.5 + len(xyz) * 200)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[200_000, 2_000_000])
    ap.add_argument("--radius", type=float, default=0.04)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sklearn-repeats-large", type=int, default=1, help="repeats >= 1 M points")
    ap.add_argument("--max-sklearn-gb", type=float, default=2.5)
    args = ap.parse_args()

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.points:
            xyz = crack_points(n)
            path = str(Path(tmp) / f"xyz_{n}.npy")
            np.save(path, xyz)
            ours_out = str(Path(tmp) / f"ours_{n}.npy")
            ours_t, ours_mb = run_in_process(
                "euclidean_clusters", path, args.radius, args.repeats, ours_out
            )
            ours = np.load(ours_out)
            need = sklearn_bytes(xyz, args.radius) / 1e9
            ref_t = ref_mb = None
            equal = "skipped"
            if need <= args.max_sklearn_gb:
                reps = args.sklearn_repeats_large if n >= 1_000_000 else args.repeats
                ref_out = str(Path(tmp) / f"ref_{n}.npy")
                ref_t, ref_mb = run_in_process("dbscan", path, args.radius, reps, ref_out)
                equal = str(same_partition(ours, np.load(ref_out)))
            else:
                print(f"{n} points: sklearn skipped (needs ~{need:.1f} GB > --max-sklearn-gb)")
            rows.append((len(xyz), int(ours.max()) + 1, ours_t, ours_mb, ref_t, ref_mb, equal))

    print(f"\nradius {args.radius} m; reference: sklearn DBSCAN(min_samples=1, n_jobs=1)")
    head = (
        f"{'points':>9} {'clusters':>8} | {'ours s':>8} {'runs':>4} {'MB':>7} | "
        f"{'sklearn s':>9} {'runs':>4} {'MB':>7} | {'speed-up':>8} {'mem ratio':>9} {'same':>5}"
    )
    print(head)
    print("-" * len(head))
    for n, k, ot, om, rt, rm, eq in rows:
        om_med = statistics.median(ot)
        if rt is None:
            ref = f"{'-':>9} {'-':>4} {'-':>7} | {'-':>8} {'-':>9}"
        else:
            rmed = statistics.median(rt)
            ratio = f"{rmed / om_med:7.1f}x"
            mem = f"{rm / om:8.1f}x" if om > 0 else f"{'-':>9}"
            ref = f"{rmed:9.2f} {len(rt):4d} {rm:7.0f} | {ratio:>8} {mem}"
        print(f"{n:9d} {k:8d} | {om_med:8.3f} {len(ot):4d} {om:7.0f} | {ref} {eq:>5}")
    print("MB = peak resident memory (ru_maxrss) over the resident memory just before the call")


if __name__ == "__main__":
    main()
