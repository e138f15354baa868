"""Speed and memory of PointConvSegNet against a reference-style PyTorch version of it.

The reference ("ref") runs the same layers with the same weights, but computes the
neighbourhoods the way the public pointconv_pytorch code does: a full pairwise-distance
matrix and a sort for every kNN, a Python loop for farthest point sampling, a full N x N
Gaussian for every density, each layer on its own. Both give the same logits (the largest
difference is printed). Peak memory: growth of the resident set (VmHWM) during one training
step, in a fresh child process per row (``--memory-only`` prints only that table).

    python benchmarks/model.py                   # 5 tiles x 2048 points, widths 1.0 and 0.25
    python benchmarks/model.py --points 512 --repeats 2 --widths 0.25    # quick
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from pointcrack3d.config import ModelConfig
from pointcrack3d.model import PointConvSegNet, level_sizes
from pointcrack3d.model.ops import gather_points, gaussian_kernel


# ---- reference-style neighbour ops (pointconv_pytorch's utils, same maths as ours) ----------
def square_distance(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    d = -2 * torch.matmul(src, dst.transpose(1, 2))
    return d + (src**2).sum(-1).unsqueeze(-1) + (dst**2).sum(-1).unsqueeze(1)


def knn_point(k: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> torch.Tensor:
    _, idx = torch.sort(square_distance(new_xyz, xyz), dim=-1)
    return idx[:, :, :k]


def fps_loop(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    b, n, _ = xyz.shape
    centroids = torch.zeros(b, npoint, dtype=torch.long)
    distance = torch.full((b, n), 1e10, dtype=torch.float64)
    pts = xyz.double()
    farthest = ((pts - pts.mean(1, keepdim=True)) ** 2).sum(-1).argmax(1)
    batch = torch.arange(b)
    for i in range(npoint):
        centroids[:, i] = farthest
        centroid = pts[batch, farthest, :].view(b, 1, 3)
        dist = torch.sum((pts - centroid) ** 2, -1)
        mask = dist < distance
        distance[mask] = dist[mask]
        farthest = torch.max(distance, -1)[1]
    return centroids


def compute_density(xyz: torch.Tensor, k: int, radius: float) -> torch.Tensor:
    sq = square_distance(xyz, xyz).clamp_min(0)
    gauss = gaussian_kernel(sq, radius)
    order = torch.sort(sq, dim=-1)[1][:, :, :k]
    mask = torch.zeros_like(gauss).scatter_(-1, order, 1.0) * (sq <= radius * radius)
    return (gauss * mask).sum(-1) / min(k, xyz.shape[1])


def three_nn_weights(xyz1: torch.Tensor, xyz2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    idx = knn_point(min(3, xyz2.shape[1]), xyz2, xyz1)
    d = (gather_points(xyz2, idx) - xyz1.unsqueeze(2)).norm(dim=-1)
    w = 1.0 / d.clamp_min(1e-10)
    return idx, w / w.sum(-1, keepdim=True)


def reference_forward(net: PointConvSegNet, xyz: torch.Tensor, feats: torch.Tensor | None):
    """The network's forward pass with every neighbourhood computed reference-style."""
    cfg = net.config
    levels, feat = [xyz], [feats]
    for i, (enc, size) in enumerate(
        zip(net.encoders, level_sizes(xyz.shape[1], cfg.n_centroids), strict=True)
    ):
        src = levels[i]
        with torch.no_grad():
            new = src if size == src.shape[1] else gather_points(src, fps_loop(src, size))
            idx = knn_point(cfg.k_encoder, src, new)
            dens = compute_density(src, cfg.k_encoder, cfg.radii[i])
        levels.append(new)
        feat.append(enc(src, feat[i], new, idx, dens))
    x = feat[4]
    for dec, i in zip(net.decoders, (3, 2, 1, 0), strict=True):
        pts = levels[i]
        with torch.no_grad():
            ii, ww = three_nn_weights(pts, levels[i + 1])
            idx = knn_point(cfg.k_decoder, pts, pts)
            dens = compute_density(pts, cfg.k_encoder, cfg.radii[i])
        x = dec(pts, feat[i], x, ii, ww, idx, dens)
    return net.classifier(net.dropout(net.head(x))).squeeze(-1)


# ---- measurement ------------------------------------------------------------------------------
def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field):
            return int(line.split()[1])
    return 0


def measure(fn, repeats: int) -> tuple[float, float]:
    """Median seconds of ``fn()`` over ``repeats`` runs after one warm-up; peak RSS growth MiB."""
    fn()
    base = _rss_kib("VmRSS")
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset the peak (VmHWM)
    except OSError:
        pass
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), max(0, _rss_kib("VmHWM") - base) / 1024


def matmul_gflops(repeats: int = 5, n: int = 2048) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    t, _ = measure(lambda: a @ b, repeats)
    return 2 * n**3 / t / 1e9


def _inputs(args: argparse.Namespace):
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(args.batch, args.points, 3, generator=g)
    feats = torch.rand(args.batch, args.points, 4, generator=g)
    target = (torch.rand(args.batch, args.points, generator=g) < 0.1).float()
    return xyz, feats, target


def _child(args: argparse.Namespace) -> None:
    """One training step of one implementation; prints the peak RSS growth in MiB."""
    impl, width = args.child.split(",")
    torch.set_num_threads(args.threads)
    xyz, feats, target = _inputs(args)
    torch.manual_seed(0)
    net = PointConvSegNet(4, ModelConfig(width=float(width)), pos_fraction=0.1)
    fn = net if impl == "ours" else (lambda x, f: reference_forward(net, x, f))
    base = _rss_kib("VmRSS")
    torch.nn.functional.binary_cross_entropy_with_logits(fn(xyz, feats), target).backward()
    print(json.dumps({"peak_mib": (_rss_kib("VmHWM") - base) / 1024}))


def peak_memory(impl: str, width: float, args: argparse.Namespace) -> float:
    cmd = [sys.executable, __file__, "--child", f"{impl},{width}", "--points", str(args.points)]
    cmd += ["--batch", str(args.batch), "--threads", str(args.threads)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])["peak_mib"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2048, help="points per tile")
    parser.add_argument("--batch", type=int, default=5, help="tiles per batch")
    parser.add_argument("--widths", default="1.0,0.25", help="width multipliers, comma-separated")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--memory-only", action="store_true", help="only the peak-memory table")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return _child(args)
    widths = [float(w) for w in args.widths.split(",")]
    if args.memory_only:
        print(f"peak RSS growth of one training step, batch {args.batch} x {args.points} points")
        for width in widths:
            for impl in ("ours", "ref"):
                print(f"width {width:>5} {impl:>5} {peak_memory(impl, width, args):>8.0f} MiB")
        return None
    torch.set_num_threads(args.threads)
    xyz, feats, target = _inputs(args)
    peak = matmul_gflops()
    print(
        f"batch {args.batch} x {args.points} points, {args.threads} threads, "
        f"median of {args.repeats}; plain 2048^2 matmul: {peak:.1f} GFLOP/s"
    )
    head = f"{'width':>5} {'impl':>5} {'fwd ms':>9} {'fwd+bwd ms':>11} {'peak MiB':>9} "
    print(head + f"{'fwd GFLOP/s':>12} {'speedup fwd':>12} {'speedup f+b':>12} {'max |diff|':>11}")
    for width in widths:
        torch.manual_seed(0)
        net = PointConvSegNet(4, ModelConfig(width=width), pos_fraction=0.1)
        impls = {
            "ours": lambda net=net: net(xyz, feats),
            "ref": lambda net=net: reference_forward(net, xyz, feats),
        }
        net.eval()
        with torch.no_grad():
            diff = (impls["ours"]() - impls["ref"]()).abs().max().item()
            with FlopCounterMode(display=False) as counter:
                impls["ours"]()
            flops = counter.get_total_flops()
        rows = {}
        for name, fn in impls.items():
            net.eval()
            with torch.no_grad():
                t_fwd, _ = measure(fn, args.repeats)
            net.train()

            def step(fn=fn, net=net) -> None:
                net.zero_grad(set_to_none=True)
                torch.nn.functional.binary_cross_entropy_with_logits(fn(), target).backward()

            t_fb, _ = measure(step, args.repeats)
            rows[name] = (t_fwd, t_fb, peak_memory(name, width, args))
        for name, (t_fwd, t_fb, mem) in rows.items():
            sf, sb = rows["ref"][0] / t_fwd, rows["ref"][1] / t_fb
            print(
                f"{width:>5} {name:>5} {t_fwd * 1e3:>9.1f} {t_fb * 1e3:>11.1f} {mem:>9.0f} "
                f"{flops / t_fwd / 1e9:>12.1f} {sf:>11.2f}x {sb:>11.2f}x {diff:>11.2e}"
            )
    print("forward GFLOP per batch counted by torch's FlopCounterMode; ref = reference style")


if __name__ == "__main__":
    main()
