"""PointConv's efficient matmul form against a slow per-neighbour-weight reference, in float64."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from pointcrack3d.model import ops
from pointcrack3d.model.layers import PointConv, PointDeconv, SharedMLP


def _randomise_batch_norms(module: nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, nn.BatchNorm1d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g, dtype=torch.float64) * 0.3)
            m.running_var.copy_(torch.rand(n, generator=g, dtype=torch.float64) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g, dtype=torch.float64) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g, dtype=torch.float64) * 0.1)


def _apply(layers: nn.Module, x: np.ndarray) -> np.ndarray:
    """Evaluate Linear / BatchNorm1d (eval) / ReLU / Sigmoid by hand on one vector."""
    for m in layers.modules():
        if isinstance(m, nn.Linear):
            x = m.weight.detach().numpy() @ x + m.bias.detach().numpy()
        elif isinstance(m, nn.BatchNorm1d):
            mean, var = m.running_mean.numpy(), m.running_var.numpy()
            x = (x - mean) / np.sqrt(var + m.eps) * m.weight.detach().numpy()
            x = x + m.bias.detach().numpy()
        elif isinstance(m, nn.ReLU):
            x = np.maximum(x, 0.0)
        elif isinstance(m, nn.Sigmoid):
            x = 1.0 / (1.0 + np.exp(-x))
    return x


def _slow_pointconv(conv: PointConv, xyz, feats, centroids, idx, density) -> np.ndarray:
    """out(p) = BN(sum_k sum_c s_k f_k[c] W_k[c, :] + b) with W_k the per-neighbour weight."""
    wc = conv.weight_net.out_channels
    lin_w = conv.linear.weight.detach().numpy()  # (out, C * wc), input index c * wc + w
    lin_w = lin_w.reshape(conv.out_channels, -1, wc)
    b_, s_, k_ = idx.shape
    out = np.zeros((b_, s_, conv.out_channels))
    for b in range(b_):
        for s in range(s_):
            nbrs = idx[b, s]
            inv = 1.0 / density[b, nbrs]
            acc = conv.linear.bias.detach().numpy().copy()
            for k in range(k_):
                j = nbrs[k]
                rel = xyz[b, j] - centroids[b, s]
                f = _apply(conv.mlp, np.concatenate([rel, feats[b, j]]))
                scale = _apply(conv.density_net, np.array([inv[k] / inv.max()]))[0]
                w = _apply(conv.weight_net, rel)  # (wc,)
                weight = np.einsum("w,ocw->co", w, lin_w)  # this neighbour's (C, out) kernel
                acc += scale * f @ weight
            out[b, s] = _apply(nn.Sequential(conv.bn, nn.ReLU()), acc)
    return out


def test_efficient_pointconv_matches_per_neighbour_reference() -> None:
    torch.manual_seed(0)
    conv = PointConv(in_channels=4, mlp=[5, 6], out_channels=7, weight_channels=8).double()
    _randomise_batch_norms(conv, 1)
    conv.eval()
    g = torch.Generator().manual_seed(3)
    xyz = torch.rand(2, 40, 3, generator=g, dtype=torch.float64)
    feats = torch.rand(2, 40, 4, generator=g, dtype=torch.float64)
    sample = ops.farthest_point_sample(xyz, 9)
    centroids = ops.gather_points(xyz, sample)
    nb = ops.knn(xyz, xyz, 6)
    density = ops.kernel_density(xyz, nb, 0.3)
    idx = ops.gather_points(nb, sample)
    with torch.no_grad():
        fast = conv(xyz, feats, centroids, idx, density).numpy()
    slow = _slow_pointconv(
        conv, xyz.numpy(), feats.numpy(), centroids.numpy(), idx.numpy(), density.numpy()
    )
    assert fast.shape == (2, 9, 7)
    assert np.abs(slow).max() > 0.1  # not a comparison of zeros
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)


def test_density_scale_changes_the_output() -> None:
    torch.manual_seed(0)
    conv = PointConv(0, [4], 5).double().eval()
    xyz = torch.rand(1, 30, 3, dtype=torch.float64)
    nb = ops.knn(xyz, xyz, 8)
    dens = ops.kernel_density(xyz, nb, 0.2)
    a = conv(xyz, None, xyz, nb, dens)
    b = conv(xyz, None, xyz, nb, dens * torch.linspace(1, 3, 30, dtype=torch.float64))
    assert not torch.allclose(a, b)
    # a constant factor on every density cancels in the per-neighbourhood normalisation
    torch.testing.assert_close(conv(xyz, None, xyz, nb, dens * 7.0), a)


def test_shared_mlp_acts_per_row_on_any_leading_shape() -> None:
    torch.manual_seed(0)
    mlp = SharedMLP(3, [4, 2]).eval()
    x = torch.randn(2, 5, 6, 3)
    out = mlp(x)
    assert out.shape == (2, 5, 6, 2)
    torch.testing.assert_close(out[1, 3, 2], mlp(x[1, 3, 2].unsqueeze(0))[0])
    assert SharedMLP(3, [])(x) is x


def test_pointdeconv_shapes_and_skip() -> None:
    torch.manual_seed(0)
    fine = torch.rand(2, 50, 3)
    coarse_idx = ops.farthest_point_sample(fine, 10)
    coarse = ops.gather_points(fine, coarse_idx)
    nb = ops.knn(fine, fine, 16)
    dens = ops.kernel_density(fine, nb, 0.2)
    ii, ww = ops.interpolation_weights(fine, coarse)
    dec = PointDeconv(in_channels=6, skip_channels=3, mlp=[8, 5])
    out = dec(fine, torch.rand(2, 50, 3), torch.rand(2, 10, 6), ii, ww, nb, dens)
    assert out.shape == (2, 50, 5) and dec.out_channels == 5
    dec0 = PointDeconv(in_channels=6, skip_channels=0, mlp=[8])
    assert dec0(fine, None, torch.rand(2, 10, 6), ii, ww, nb, dens).shape == (2, 50, 8)
