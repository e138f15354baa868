"""Neighbour operations of the PointConv network: kNN, farthest point sampling, density, 3-NN.

Indices are computed without gradient (they are integers); every gather stays in torch so
autograd flows through features and coordinates. On CPU the index work runs in compiled code
that needs no build step (pykdtree for kNN, numba for farthest point sampling); on CUDA the same
functions use torch (``cdist`` + ``topk``, a vectorised sampling loop on the GPU). Pass
``backend="torch"`` to force the torch path on any device (the tests compare the two).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from torch import Tensor

from pointcrack3d.errors import BadInputError

_BACKENDS = ("auto", "torch", "native")


def _use_native(x: Tensor, backend: str) -> bool:
    if backend not in _BACKENDS:
        raise BadInputError(None, f"backend {backend!r} is not one of {list(_BACKENDS)}")
    if backend == "native" and x.device.type != "cpu":
        raise BadInputError(None, f"backend 'native' runs on CPU tensors only, got {x.device}")
    return backend == "native" or (backend == "auto" and x.device.type == "cpu")


def _check_xyz(name: str, xyz: Tensor) -> None:
    if xyz.dim() != 3 or xyz.shape[-1] != 3 or xyz.shape[1] < 1:
        shape = tuple(xyz.shape)
        raise BadInputError(None, f"{name} must have shape (B, N, 3) with N >= 1, got {shape}")


def gather_points(x: Tensor, idx: Tensor) -> Tensor:
    """Pick rows of ``x`` per batch element: ``out[b, ...] = x[b, idx[b, ...]]``.

    Args:
        x: Values per point, shape (B, N, C) or (B, N).
        idx: Indices into N, shape (B, ...), int64.

    Returns:
        Shape idx.shape + (C,), or idx.shape for 2-D ``x``; differentiable in ``x``.
    """
    b, n = x.shape[:2]
    offsets = (torch.arange(b, device=x.device) * n).view((b,) + (1,) * (idx.dim() - 1))
    flat = (idx + offsets).reshape(-1)
    out = x.reshape((b * n,) + x.shape[2:]).index_select(0, flat)
    return out.view(idx.shape + x.shape[2:])


@torch.no_grad()
def knn(query: Tensor, points: Tensor, k: int, backend: str = "auto") -> Tensor:
    """Indices of the ``k`` nearest ``points`` of every query point, nearest first.

    Args:
        query: Query coordinates, shape (B, S, 3).
        points: Searched coordinates, shape (B, N, 3), same dtype as ``query``.
        k: Neighbours wanted; ``min(k, N)`` columns come back.
        backend: "auto" (pykdtree on CPU, torch elsewhere), "native" or "torch".

    Returns:
        Neighbour indices into N, shape (B, S, min(k, N)), int64, on ``query``'s device.
    """
    _check_xyz("query", query)
    _check_xyz("points", points)
    if k < 1:
        raise BadInputError(None, f"k must be at least 1, got {k}")
    k = min(k, points.shape[1])
    if not _use_native(query, backend):
        dist = torch.cdist(query, points)
        return dist.topk(k, dim=-1, largest=False, sorted=True).indices
    from pykdtree.kdtree import KDTree

    q = np.ascontiguousarray(query.detach().numpy())
    p = np.ascontiguousarray(points.detach().numpy().astype(q.dtype, copy=False))
    out = np.empty((q.shape[0], q.shape[1], k), dtype=np.int64)
    for b in range(q.shape[0]):  # a handful of tiles; each query is one compiled call
        _, idx = KDTree(p[b]).query(q[b], k=k)
        out[b] = idx.reshape(q.shape[1], k)
    return torch.from_numpy(out)


@numba.njit(cache=True, parallel=True)
def _fps_numba(xyz: np.ndarray, n: int, out: np.ndarray) -> None:  # pragma: no cover - jitted
    for b in numba.prange(xyz.shape[0]):  # the tiles of a batch on every core
        pts = xyz[b]
        m = pts.shape[0]
        cx = pts[:, 0].mean()
        cy = pts[:, 1].mean()
        cz = pts[:, 2].mean()
        cur = 0
        best = -1.0
        for j in range(m):
            d = (pts[j, 0] - cx) ** 2 + (pts[j, 1] - cy) ** 2 + (pts[j, 2] - cz) ** 2
            if d > best:
                best = d
                cur = j
        dist = np.full(m, np.inf)
        for i in range(n):
            out[b, i] = cur
            x, y, z = pts[cur, 0], pts[cur, 1], pts[cur, 2]
            best = -1.0
            nxt = 0
            for j in range(m):
                d = (pts[j, 0] - x) ** 2 + (pts[j, 1] - y) ** 2 + (pts[j, 2] - z) ** 2
                if d < dist[j]:
                    dist[j] = d
                if dist[j] > best:
                    best = dist[j]
                    nxt = j
            cur = nxt


@torch.no_grad()
def farthest_point_sample(xyz: Tensor, n: int, backend: str = "auto") -> Tensor:
    """Deterministic farthest point sampling of ``n`` points per tile.

    The first point is the one farthest from the tile's mean (ties: lowest index), so the
    chosen set does not depend on the order of the points; each next point maximises the
    squared distance to those already chosen (ties: lowest index). Distances in float64.

    Args:
        xyz: Coordinates, shape (B, N, 3).
        n: Points to keep, 1 <= n <= N.
        backend: "auto" (numba on CPU, torch elsewhere), "native" or "torch".

    Returns:
        Indices into N in the order chosen, shape (B, n), int64.
    """
    _check_xyz("xyz", xyz)
    if not 1 <= n <= xyz.shape[1]:
        raise BadInputError(None, f"n must be in [1, {xyz.shape[1]}], got {n}")
    if _use_native(xyz, backend):
        pts = np.ascontiguousarray(xyz.detach().numpy(), dtype=np.float64)
        out = np.empty((pts.shape[0], n), dtype=np.int64)
        _fps_numba(pts, n, out)
        return torch.from_numpy(out)
    pts = xyz.detach().double()
    b = pts.shape[0]
    rows = torch.arange(b, device=pts.device)
    cur = ((pts - pts.mean(dim=1, keepdim=True)) ** 2).sum(-1).argmax(dim=1)
    dist = torch.full(pts.shape[:2], math.inf, dtype=pts.dtype, device=pts.device)
    out = torch.empty((b, n), dtype=torch.int64, device=pts.device)
    for i in range(n):  # one step per sample, vectorised over the batch and the points
        out[:, i] = cur
        d = ((pts - pts[rows, cur].unsqueeze(1)) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        cur = dist.argmax(dim=1)
    return out


def gaussian_kernel(sq_dist: Tensor, bandwidth: float) -> Tensor:
    """3-D Gaussian kernel ``exp(-d² / 2h²) / (2π h²)^(3/2)`` of squared distances."""
    h2 = bandwidth * bandwidth
    return torch.exp(sq_dist / (-2.0 * h2)) / (2.0 * math.pi * h2) ** 1.5


@torch.no_grad()
def kernel_density(xyz: Tensor, neighbours: Tensor, radius: float) -> Tensor:
    """Gaussian kernel density of every point from its nearest neighbours within ``radius``.

    ``density_i = (1/K) * sum_k [d_ik <= r] * G_h(d_ik)`` over the K neighbour indices given
    (the point itself included, so the density is never zero), with bandwidth h = r.

    Args:
        xyz: Coordinates, shape (B, N, 3).
        neighbours: Each point's K nearest points of the same set, shape (B, N, K).
        radius: Ball radius r, also the kernel bandwidth.

    Returns:
        Density per point, shape (B, N), dtype of ``xyz``.
    """
    if not radius > 0:
        raise BadInputError(None, f"radius must be positive, got {radius}")
    sq = ((gather_points(xyz, neighbours) - xyz.unsqueeze(2)) ** 2).sum(-1)
    kern = gaussian_kernel(sq, radius) * (sq <= radius * radius)
    return kern.mean(dim=-1)


@torch.no_grad()
def interpolation_weights(
    xyz: Tensor, coarse_xyz: Tensor, k: int = 3, backend: str = "auto"
) -> tuple[Tensor, Tensor]:
    """The k nearest coarse points of every fine point and their inverse-distance weights.

    Args:
        xyz: Fine coordinates, shape (B, N, 3).
        coarse_xyz: Coarse coordinates, shape (B, S, 3).
        k: Neighbours (3 in PointConv); ``min(k, S)`` are used.
        backend: As for :func:`knn`.

    Returns:
        ``(idx, weights)``, both shape (B, N, min(k, S)); weights ``1/max(d, 1e-10)``
        normalised to sum to one per fine point.
    """
    idx = knn(xyz, coarse_xyz, k, backend=backend).to(xyz.device)
    d = (gather_points(coarse_xyz, idx) - xyz.unsqueeze(2)).norm(dim=-1)
    w = 1.0 / d.clamp_min(1e-10)
    return idx, w / w.sum(dim=-1, keepdim=True)


def interpolate(features: Tensor, idx: Tensor, weights: Tensor) -> Tensor:
    """Inverse-distance interpolation: ``out[b, i] = sum_k w[b, i, k] * features[b, idx[b, i, k]]``.

    Args:
        features: Coarse features, shape (B, S, C).
        idx: From :func:`interpolation_weights`, shape (B, N, k).
        weights: From :func:`interpolation_weights`, shape (B, N, k).

    Returns:
        Fine features, shape (B, N, C), differentiable in ``features``.
    """
    return (gather_points(features, idx) * weights.unsqueeze(-1).to(features.dtype)).sum(dim=2)
