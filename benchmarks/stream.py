"""Detection block by block against the whole-scan run: time, peak memory, equal outputs.

    python benchmarks/stream.py                      # 4 `train` panels (synth --panels 4)
    python benchmarks/stream.py --panels 8 --limit 1.5GB --workers 2

Each run is a fresh process (``pointcrack3d detect``), so its peak resident memory (the
child's ru_maxrss) is that run's alone; Dask workers are processes of their own and are not
in it. Reference, in the same run: the whole-scan run of the same scan. Also printed: the
memory of a process that only loads the model (the base the constants of
``pointcrack3d/stream.py`` start from) and the bytes per point each run took above it.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from _child import run_child

HERE = Path(__file__).parent

CHILD = r"""
import json, resource, sys, time
args = sys.argv[1:]
t0 = time.perf_counter()
if args[0] == "base":
    from pointcrack3d.model.file import default_model_path, load_model
    load_model(default_model_path())
else:
    from pointcrack3d.cli import main
    code = main(["detect", *args, "--no-progress", "--overwrite"])
    assert code == 0, code
print(json.dumps({"wall_s": time.perf_counter() - t0,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run(*args: str) -> dict:
    return run_child(CHILD, *args)


def make_scan(panels: int, seed: int) -> Path:
    """``panels`` simulated `train` scans side by side (``synth --panels``), cached."""
    data = HERE / ".data"
    data.mkdir(exist_ok=True)
    path = data / f"stream_train_{panels}panels_{seed}.ply"
    if not path.exists():
        subprocess.run(
            [sys.executable, "-m", "pointcrack3d", "synth", str(path), "--preset", "train",
             "--seed", str(seed), "--panels", str(panels), "--overwrite"],
            check=True, capture_output=True,
        )  # fmt: skip
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panels", type=int, default=4, help="train panels side by side (4)")
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--limit", default="1GB", help="--memory-limit of the block run (1GB)")
    ap.add_argument("--workers", type=int, default=0, help="also run on N Dask workers")
    args = ap.parse_args()
    from pointcrack3d.io import read_cloud
    from pointcrack3d.io.chunks import point_count

    scan = make_scan(args.panels, args.seed)
    n = point_count(scan)
    out = Path(tempfile.mkdtemp(prefix="pc3d-stream-"))
    base = run("base")
    whole = run(str(scan), "-o", str(out / "whole"))
    blocks = run(str(scan), "-o", str(out / "blocks"), "--memory-limit", args.limit)
    rows = [("whole scan (reference)", whole), (f"blocks, --memory-limit {args.limit}", blocks)]
    if args.workers:
        dask = run(str(scan), "-o", str(out / "dask"), "--memory-limit", args.limit,
                   "--workers", str(args.workers))  # fmt: skip
        rows.append((f"blocks on {args.workers} Dask workers", dask))
    print(f"\nscan: {scan.name}, {n:,} points; base (model loaded) {base['peak_rss_mb']:.0f} MB")
    print(f"{'run':<36}{'wall s':>9}{'x ref':>7}{'peak MB':>9}{'x ref':>7}{'B/pt':>7}")
    for name, r in rows:
        per_point = (r["peak_rss_mb"] - base["peak_rss_mb"]) * 2**20 / n
        print(f"{name:<36}{r['wall_s']:>9.1f}{r['wall_s'] / whole['wall_s']:>7.2f}"
              f"{r['peak_rss_mb']:>9.0f}{r['peak_rss_mb'] / whole['peak_rss_mb']:>7.2f}"
              f"{per_point:>7.0f}")  # fmt: skip
    ref = read_cloud(out / "whole" / f"{scan.stem}.cracks.ply")
    for name, folder in (("blocks", "blocks"), ("dask", "dask")):
        path = out / folder / f"{scan.stem}.cracks.ply"
        if path.exists():
            got = read_cloud(path)
            dp = float(np.abs(got.fields["crack_prob"] - ref.fields["crack_prob"]).max())
            same = bool((got.fields["crack_id"] == ref.fields["crack_id"]).all())
            print(f"{name}: max |Δ crack_prob| {dp:.1e}, crack ids identical: {same}")


if __name__ == "__main__":
    main()
