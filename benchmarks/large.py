"""A scan larger than memory: detection block by block of a simulated LAZ, peak memory bounded.

    python benchmarks/large.py                 # 10 `benchmark` panels, ~100 M points
    python benchmarks/large.py --panels 2 --limit 2GB

The scan is simulated a panel at a time (``pointcrack3d synth --panels N``, cached under
benchmarks/.data/) and detected in a fresh process with ``--memory-limit``; printed: time per
stage, points per second and the child's peak resident memory (ru_maxrss) against the limit,
and, as the reference in the same run, the time to read and write the same LAZ chunk by chunk
with no detection (the I/O floor).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from _child import run_child

HERE = Path(__file__).parent

CHILD = r"""
import json, resource, sys, time
from pathlib import Path
mode, scan, out, limit = sys.argv[1:5]
t0 = time.perf_counter()
if mode == "io":
    from pointcrack3d.io.chunks import ChunkReader, ChunkWriter
    from pointcrack3d.io.las import LasSummary
    reader = ChunkReader(scan)
    for _ in reader.survey():
        pass
    summary = LasSummary()
    for chunk in reader:
        summary.update(chunk)
    writer = ChunkWriter(Path(out) / "io.laz", reader.n, summary, overwrite=True)
    for chunk in reader:
        writer.write(chunk)
    writer.close()
    timings, n = {}, reader.n
else:
    from pointcrack3d.config import DetectConfig
    from pointcrack3d.detect import detection_outputs, resolved_config
    from pointcrack3d.model.file import default_model_path, load_model
    from pointcrack3d.stream import detect_file, parse_size
    bundle = load_model(default_model_path())
    config = resolved_config(DetectConfig(device="cpu"), bundle)
    outputs = detection_outputs(out, "large", ".laz")
    result = detect_file(scan, bundle, config, outputs, memory_limit=parse_size(limit),
                         overwrite=True)
    timings, n = result.timings, result.n_points
    timings["blocks"], timings["cracks"] = result.n_blocks, len(result.cracks)
print(json.dumps({"wall_s": time.perf_counter() - t0, "n": n, **timings,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def child(*args: str) -> dict:
    return run_child(CHILD, *args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panels", type=int, default=10, help="benchmark-preset panels (10)")
    ap.add_argument("--preset", default="benchmark")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--limit", default="4GB", help="--memory-limit of detection (4GB)")
    args = ap.parse_args()
    data = HERE / ".data"
    data.mkdir(exist_ok=True)
    scan = data / f"large_{args.preset}_{args.panels}x_{args.seed}.laz"
    if not scan.exists():
        subprocess.run(
            [sys.executable, "-m", "pointcrack3d", "synth", str(scan), "--preset", args.preset,
             "--seed", str(args.seed), "--panels", str(args.panels), "--overwrite"],
            check=True,
        )  # fmt: skip
    out = data / "large_out"
    out.mkdir(exist_ok=True)
    io = child("io", str(scan), str(out), args.limit)
    det = child("detect", str(scan), str(out), args.limit)
    n = det["n"]
    print(f"\nscan: {scan.name}, {n:,} points; --memory-limit {args.limit}")
    for key in ("read", "tile", "network", "merge", "cluster", "measure", "write"):
        print(f"  {key:<10}{det.get(key, 0.0):>10.1f} s")
    print(f"  {'total':<10}{det['wall_s']:>10.1f} s   {n / det['wall_s'] / 1e3:.0f} k points/s; "
          f"I/O floor (read + write, no detection) {io['wall_s']:.1f} s, "
          f"{det['wall_s'] / io['wall_s']:.1f}x")  # fmt: skip
    print(f"  blocks {det['blocks']}, cracks {det['cracks']}")
    print(f"  peak RSS {det['peak_rss_mb']:.0f} MB (I/O floor {io['peak_rss_mb']:.0f} MB)")


if __name__ == "__main__":
    main()
