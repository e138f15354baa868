"""Detection on a large simulated scan: wall time per stage and peak memory.

    python benchmarks/detect.py                  # the 10 M-point "benchmark" preset
    python benchmarks/detect.py --preset train   # ~0.5 M points, quicker
    python benchmarks/detect.py --model FILE     # another model
    python benchmarks/detect.py --reference REV  # also an earlier revision's pipeline

The scan is simulated once and cached under benchmarks/.data/. Each run happens in a fresh
process so its peak resident memory (ru_maxrss of that child) is the detection's alone.
Reference, in the same run: reading and writing the same cloud with no detection (the I/O
floor), so the table shows how many times the I/O floor detection costs. With ``--reference
REV`` the detection of a git revision of this repository (checked out in a temporary
worktree, with its own shipped model) runs as well, right after, and the table shows the
speed-up over it and whether the two runs wrote the same outputs.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

from _child import run_child

HERE = Path(__file__).resolve().parent

CHILD = r"""
import json, resource, sys, time
import pointcrack3d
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
    timings["points"] = len(cloud)
timings["package"] = pointcrack3d.__file__
timings["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(timings))
"""


#: What a run reports besides its stages' times.
NOT_TIMES = ("peak_rss_mb", "cracks", "points", "package")


def run(mode: str, scan: Path, out: Path, model: str = "", root: str | None = None) -> dict:
    return run_child(CHILD, mode, str(scan), str(out), model, package_root=root)


def simulated(preset: str, seed: int) -> Path:
    """The cached scan of a preset and seed, simulated the first time."""
    from pointcrack3d.io import write_cloud
    from pointcrack3d.synth import make_scene

    data = HERE / ".data"
    data.mkdir(exist_ok=True)
    scan = data / f"detect_{preset}_{seed}.ply"
    if not scan.exists():
        t0 = time.perf_counter()
        scene = make_scene(preset, seed=seed)
        write_cloud(scene.cloud, scan, overwrite=True)
        print(f"simulated {len(scene.cloud)} points in {time.perf_counter() - t0:.1f} s")
    return scan


def run_revision(rev: str, scan: Path, out: Path) -> dict:
    """The detection of git revision ``rev``, from a temporary worktree, after a warm-up run
    on a tiny scan (so that its numba kernels are compiled and cached, as this checkout's
    are)."""
    out.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tree = str(Path(tmp) / "tree")
        git = ["git", "-C", str(HERE.parent)]
        subprocess.run([*git, "worktree", "add", "--detach", tree, rev], check=True,
                       capture_output=True)  # fmt: skip
        try:
            run("detect", simulated("tiny", 11), out, "", root=tree)
            found = run("detect", scan, out, "", root=tree)
            if not found["package"].startswith(tree):
                raise SystemExit(f"the reference run imported {found['package']}, not {rev}")
            return found
        finally:
            subprocess.run([*git, "worktree", "remove", "--force", tree], check=True)


def _dxf_entities(path: Path) -> list:
    """Each model-space entity of a DXF file: type, layer and points (the header's dates and
    GUIDs differ from file to file)."""
    import ezdxf

    return [(e.dxftype(), e.dxf.layer, [tuple(v) for v in e.points()])
            for e in ezdxf.readfile(path).modelspace()]  # fmt: skip


def differing_outputs(a: Path, b: Path) -> list[str]:
    """Names of the detection outputs (``scan.cracks.*``) that differ between folders ``a``
    and ``b`` (byte for byte; DXF by its entities), or are missing from either."""
    import filecmp

    def same(name: str) -> bool:
        if not ((a / name).is_file() and (b / name).is_file()):
            return False
        if name.endswith(".dxf"):
            return _dxf_entities(a / name) == _dxf_entities(b / name)
        return filecmp.cmp(a / name, b / name, shallow=False)

    names = sorted({p.name for d in (a, b) for p in d.glob("scan.cracks.*")})
    return [name for name in names if not same(name)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="benchmark", help="synthetic preset (benchmark, train)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--model", default="", help="model file (default: the shipped model)")
    ap.add_argument("--reference", metavar="REV", help="also detect with this git revision")
    args = ap.parse_args()
    scan = simulated(args.preset, args.seed)
    out = HERE / ".data" / "out"
    out.mkdir(exist_ok=True)
    ref = run("io", scan, out)
    run("detect", simulated("tiny", 11), out, args.model)  # warm-up: numba's kernels cached
    det = run("detect", scan, out, args.model)
    old = run_revision(args.reference, scan, out / "reference") if args.reference else None
    runs = [("detect s", det), ("reference s", ref)]
    if old is not None:
        runs.insert(1, (f"{args.reference[:10]} s", old))

    def total(t: dict) -> float:
        return sum(v for k, v in t.items() if k not in NOT_TIMES)

    print(f"\nscan: {scan.name}; reference = read + write with no detection (same process kind)")
    print(f"{'stage':<12}" + "".join(f"{name:>16}" for name, _ in runs))
    for key in ("read", "tile", "network", "merge", "cluster", "measure", "write"):
        print(f"{key:<12}" + "".join(f"{t.get(key, float('nan')):>16.2f}" for _, t in runs))
    print(f"{'total':<12}" + "".join(f"{total(t):>16.2f}" for _, t in runs))
    print(f"{'peak RSS MB':<12}" + "".join(f"{t['peak_rss_mb']:>16.0f}" for _, t in runs))
    n = det.get("points", 0)
    print(f"detection: {total(det) / total(ref):.1f}x the I/O floor", end="")
    if old is not None:
        print(f", {total(old) / total(det):.2f}x faster than {args.reference}", end="")
    print(f"; cracks found: {det['cracks']}" + ("" if old is None else f" ({old['cracks']})"))
    if old is not None:
        differ = differing_outputs(out, out / "reference")
        print("outputs identical to the reference's (DXF: its entities)" if not differ
              else "outputs differ from the reference's: " + ", ".join(differ))  # fmt: skip
    if n:
        print(f"{n / total(det) / 1000:.0f} k points/s end to end")


if __name__ == "__main__":
    main()
