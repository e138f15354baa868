"""Neighbour ops: exact answers on tiny cases, native (pykdtree/numba) against torch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pointcrack3d.errors import BadInputError
from pointcrack3d.model import ops


def _line(xs: list[float]) -> torch.Tensor:
    pts = torch.zeros(1, len(xs), 3, dtype=torch.float64)
    pts[0, :, 0] = torch.tensor(xs, dtype=torch.float64)
    return pts


def test_gather_points_picks_rows_per_tile() -> None:
    x = torch.arange(2 * 4 * 2, dtype=torch.float32).view(2, 4, 2)
    idx = torch.tensor([[[3, 0]], [[1, 1]]])
    out = ops.gather_points(x, idx)
    assert out.shape == (2, 1, 2, 2)
    assert out[0, 0].tolist() == [[6.0, 7.0], [0.0, 1.0]]
    assert out[1, 0].tolist() == [[10.0, 11.0], [10.0, 11.0]]
    assert ops.gather_points(x[..., 0], idx).tolist() == [[[6.0, 0.0]], [[10.0, 10.0]]]


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_knn_on_a_line_is_exact(backend: str) -> None:
    pts = _line([0.0, 1.0, 3.0, 7.0])
    idx = ops.knn(_line([2.9, 0.2]), pts, 2, backend=backend)
    assert idx.tolist() == [[[2, 1], [0, 1]]]
    # more neighbours asked than points: every point, nearest first
    assert ops.knn(_line([6.0]), pts, 10, backend=backend).tolist() == [[[3, 2, 1, 0]]]


def test_knn_native_matches_torch_on_random_tiles() -> None:
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3, 300, 3, generator=g)
    q = torch.rand(3, 50, 3, generator=g)
    a = ops.knn(q, pts, 16, backend="native")
    b = ops.knn(q, pts, 16, backend="torch")
    assert a.dtype == torch.int64 and a.shape == (3, 50, 16)
    assert torch.equal(a, b)


def test_knn_rejects_bad_arguments() -> None:
    pts = torch.rand(1, 5, 3)
    with pytest.raises(BadInputError, match="k must be"):
        ops.knn(pts, pts, 0)
    with pytest.raises(BadInputError, match=r"\(B, N, 3\)"):
        ops.knn(pts[..., :2], pts, 2)
    with pytest.raises(BadInputError, match="backend"):
        ops.knn(pts, pts, 2, backend="faiss")


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_fps_on_a_line_is_exact(backend: str) -> None:
    # mean 3.2: farthest is 10 (index 4); then 0; then 3 (distance 3 to the set {0, 10})
    idx = ops.farthest_point_sample(_line([0.0, 1.0, 2.0, 3.0, 10.0]), 3, backend=backend)
    assert idx.tolist() == [[4, 0, 3]]


def test_fps_native_matches_torch_and_ignores_point_order() -> None:
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(2, 500, 3, generator=g)
    a = ops.farthest_point_sample(pts, 64, backend="native")
    b = ops.farthest_point_sample(pts, 64, backend="torch")
    assert torch.equal(a, b)
    assert all(len(set(row.tolist())) == 64 for row in a)
    perm = torch.randperm(500, generator=g)
    c = ops.farthest_point_sample(pts[:, perm], 64)
    assert torch.equal(perm[c], a)  # the same points, chosen in the same order


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_fps_on_identical_points_is_defined(backend: str) -> None:
    pts = torch.full((1, 8, 3), 0.5)
    assert ops.farthest_point_sample(pts, 4, backend=backend).tolist() == [[0, 0, 0, 0]]


def test_fps_rejects_too_many_samples() -> None:
    with pytest.raises(BadInputError, match="n must be in"):
        ops.farthest_point_sample(torch.rand(1, 5, 3), 6)


def test_kernel_density_by_hand() -> None:
    pts = _line([0.0, 0.05, 0.3])
    r = 0.1
    neighbours = ops.knn(pts, pts, 3)
    dens = ops.kernel_density(pts, neighbours, r)

    def g(d: float) -> float:
        return math.exp(-(d * d) / (2 * r * r)) / (2 * math.pi * r * r) ** 1.5

    # point 0 sees itself and point 1 (0.05 <= r); point 2 is beyond r for everyone
    expected = [(g(0) + g(0.05)) / 3, (g(0) + g(0.05)) / 3, g(0) / 3]
    np.testing.assert_allclose(dens[0].numpy(), expected, rtol=1e-12)


def test_kernel_density_radius_is_inclusive() -> None:
    pts = _line([0.0, 0.25])
    dens = ops.kernel_density(pts, ops.knn(pts, pts, 2), 0.25)
    h2 = 0.25**2
    expected = (1 + math.exp(-0.5)) / (2 * (2 * math.pi * h2) ** 1.5)
    np.testing.assert_allclose(dens[0].numpy(), [expected, expected], rtol=1e-12)


def test_interpolation_weights_by_hand() -> None:
    coarse = _line([1.0, 2.0, 4.0, 100.0])
    fine = _line([0.0, 2.0])
    idx, w = ops.interpolation_weights(fine, coarse)
    assert idx.tolist() == [[[0, 1, 2], [1, 0, 2]]]
    np.testing.assert_allclose(w[0, 0].numpy(), np.array([1, 0.5, 0.25]) / 1.75, rtol=1e-12)
    # a fine point on a coarse point takes (to 1e-9) that point's value
    assert w[0, 1, 0].item() > 1 - 1e-9
    feats = torch.tensor([[[1.0], [2.0], [3.0], [4.0]]], dtype=torch.float64)
    out = ops.interpolate(feats, idx, w)
    np.testing.assert_allclose(out[0, 0, 0].item(), (1 + 2 * 0.5 + 3 * 0.25) / 1.75)
    np.testing.assert_allclose(out[0, 1, 0].item(), 2.0, atol=1e-9)


def test_interpolation_from_fewer_than_three_points() -> None:
    idx, w = ops.interpolation_weights(torch.rand(2, 10, 3), torch.rand(2, 2, 3))
    assert idx.shape == (2, 10, 2)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 10))


def test_ops_on_identical_points_stay_finite() -> None:
    pts = torch.zeros(2, 16, 3)
    nb = ops.knn(pts, pts, 8)
    assert nb.shape == (2, 16, 8) and int(nb.max()) < 16
    assert torch.isfinite(ops.kernel_density(pts, nb, 0.1)).all()
    _, w = ops.interpolation_weights(pts, pts[:, :4])
    assert torch.isfinite(w).all()


@pytest.mark.gpu
def test_cuda_ops_match_cpu() -> None:
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(2, 2048, 3, generator=g)
    cuda = pts.cuda()
    assert torch.equal(ops.knn(cuda, cuda, 32).cpu(), ops.knn(pts, pts, 32))
    assert torch.equal(
        ops.farthest_point_sample(cuda, 512).cpu(), ops.farthest_point_sample(pts, 512)
    )
