"""Detection on a large simulated scan: wall time per stage and peak memory.

    python benchmarks/detect.py                  # the 10 M-point "benchmark" preset
    python benchmarks/detect.py --preset train   # ~0.5 M points, quicker
    python benchmarks/detect.py --model FILE     # another model

The scan is simulated once and cached under benchmarks/.data/. Each run happens in a fresh
process so its peak resident memory (ru_maxrss of that child) is the detection's alone.
Reference, in the same run: reading and writing the same cloud with no detection (the I/O
floor), so the table shows how many times the I/O floor detection costs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from _child import run_child

HERE = Path(__file__).parent

CHILD = r"""
import json, resource, sys, time
from pointcrack3d.config import DetectConfig
from pointcrack3d.io import read_cloud, write_cloud
from pointcrack3d.model.file import default_model_path, load_model
from pointcrack3d.detect import detect_cloud, detection_outputs, write_detection
mode, scan, out, model = sys.argv[1:5]
t0 = time.perf_counter(); cloud = read_cloud(scan); t_read = time.perf_counter() - t0
if mode == "io":
    t0 = time.perf_counter(); write_cloud(cloud, out + "/io.ply", overwrite=True)
    timings = {"read": t_read, "write": time.perf_counter() - t0}
else:
    det = detect_cloud(cloud, load_model(model or default_model_path()), DetectConfig())
    t0 = time.perf_counter()
    write_detection(cloud, det, detection_outputs(out, "scan", ".ply"), overwrite=True)
    timings = {"read": t_read, **det.timings, "write": time.perf_counter() - t0}
    timings["cracks"] = len(det.cracks)
timings["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(timings))
"""


def run(mode: str, scan: Path, out: Path, model: str = "") -> dict:
    return run_child(CHILD, mode, str(scan), str(out), model)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="benchmark", help="synthetic preset (benchmark, train)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--model", default="", help="model file (default: the shipped model)")
    args = ap.parse_args()
    from pointcrack3d.io import write_cloud
    from pointcrack3d.synth import make_scene

    data = HERE / ".data"
    data.mkdir(exist_ok=True)
    scan = data / f"detect_{args.preset}_{args.seed}.ply"
    if not scan.exists():
        t0 = time.perf_counter()
        scene = make_scene(args.preset, seed=args.seed)
        write_cloud(scene.cloud, scan, overwrite=True)
        print(f"simulated {len(scene.cloud)} points in {time.perf_counter() - t0:.1f} s")
    out = data / "out"
    out.mkdir(exist_ok=True)
    ref = run("io", scan, out)
    det = run("detect", scan, out, args.model)
    total_det = sum(v for k, v in det.items() if k not in ("peak_rss_mb", "cracks"))
    total_ref = ref["read"] + ref["write"]
    print(f"\nscan: {scan.name}; reference = read + write with no detection (same process kind)")
    print(f"{'stage':<12}{'detect s':>12}{'reference s':>14}")
    for key in ("read", "tile", "network", "merge", "cluster", "measure", "write"):
        print(f"{key:<12}{det.get(key, float('nan')):>12.2f}{ref.get(key, float('nan')):>14.2f}")
    print(f"{'total':<12}{total_det:>12.2f}{total_ref:>14.2f}   ratio {total_det / total_ref:.1f}x")
    print(f"{'peak RSS MB':<12}{det['peak_rss_mb']:>12.0f}{ref['peak_rss_mb']:>14.0f}")
    print(f"cracks found: {det['cracks']}")


if __name__ == "__main__":
    main()
