"""PointConv and PointDeconv layers (Wu, Qi and Fuxin, "PointConv", CVPR 2019).

Not PyG's ``PointConv``, which is PointNet++'s set-abstraction layer. The layers take the
neighbour indices, densities and interpolation weights from the caller (see
:mod:`pointcrack3d.model.ops`), so the index work is done once per level and shared.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pointcrack3d.model.ops import gather_points, interpolate


class SharedMLP(nn.Module):
    """Linear + batch norm + ReLU layers applied to the last axis of a tensor of any shape.

    Args:
        in_channels: Input channels.
        channels: Output channels of each layer; empty for the identity.
        last_activation: Apply batch norm and ReLU after the last layer too.
    """

    def __init__(self, in_channels: int, channels: Sequence[int], last_activation: bool = True):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for i, out in enumerate(channels):
            layers.append(nn.Linear(c, out))
            if last_activation or i < len(channels) - 1:
                layers += [nn.BatchNorm1d(out), nn.ReLU(inplace=True)]
            c = out
        self.layers = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, x: Tensor) -> Tensor:
        """Shape (..., in_channels) to (..., out_channels)."""
        if len(self.layers) == 0:
            return x
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        if self.training:
            x = self.layers(x)
        else:  # eval: each batch norm folded into its linear layer, one pass per layer
            mods = list(self.layers)
            for i, m in enumerate(mods):
                if isinstance(m, nn.Linear):
                    bn = mods[i + 1] if i + 1 < len(mods) else None
                    if isinstance(bn, nn.BatchNorm1d):
                        x = torch.relu_(_linear_bn(x, m, bn))
                    else:
                        x = m(x)
        return x.view(shape + (self.out_channels,))


def _linear_bn(x: Tensor, linear: nn.Linear, bn: nn.BatchNorm1d) -> Tensor:
    """``bn(linear(x))`` in eval mode as one linear layer with folded weights."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    bias = (linear.bias - bn.running_mean) * scale + bn.bias
    return F.linear(x, linear.weight * scale.unsqueeze(1), bias)


class PointConv(nn.Module):
    """One PointConv layer in the efficient form (Wu et al. 2019, §3.3, Fig. 5).

    For every centroid p with K neighbours p_k carrying features f_k:
    ``out(p) = ReLU(BN(L(sum_k s_k * m(f_k, p_k - p) ⊗ W(p_k - p))))`` where ``m`` is a shared
    MLP on the grouped features (relative xyz first), ``W`` the weight net (3 → weight
    channels), ``s_k`` the inverse-density scale (the neighbour's inverse density divided by
    the neighbourhood's maximum, through a 1 → 16 → 1 MLP ending in a sigmoid) and ``L`` one
    linear layer over (channels × weight channels). The sum over k is one batched matmul.

    Args:
        in_channels: Feature channels per input point, without xyz (0 for xyz only).
        mlp: Hidden channels of ``m``; empty to convolve the raw grouped features.
        out_channels: Output channels.
        weight_channels: Output channels of the weight net.
        density_hidden: Hidden channels of the density MLP.
    """

    def __init__(
        self,
        in_channels: int,
        mlp: Sequence[int],
        out_channels: int,
        weight_channels: int = 32,
        density_hidden: int = 16,
    ):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.mlp = SharedMLP(in_channels + 3, mlp)
        self.weight_net = SharedMLP(3, [weight_channels])
        self.density_net = nn.Sequential(
            SharedMLP(1, [density_hidden, 1], last_activation=False), nn.Sigmoid()
        )
        self.linear = nn.Linear(self.mlp.out_channels * weight_channels, out_channels)
        self.bn = nn.BatchNorm1d(out_channels)

    def forward(
        self,
        xyz: Tensor,
        features: Tensor | None,
        centroids: Tensor,
        idx: Tensor,
        density: Tensor,
    ) -> Tensor:
        """Convolve the neighbourhoods of ``centroids``.

        Args:
            xyz: Input point coordinates, shape (B, N, 3).
            features: Input point features, shape (B, N, in_channels), or None when 0.
            centroids: Output point coordinates, shape (B, S, 3).
            idx: K neighbours of each centroid among the input points, shape (B, S, K).
            density: Kernel density of each input point, shape (B, N), positive.

        Returns:
            Output features, shape (B, S, out_channels).
        """
        rel = gather_points(xyz, idx) - centroids.unsqueeze(2)  # (B, S, K, 3)
        grouped = rel if features is None else torch.cat([rel, gather_points(features, idx)], -1)
        grouped = self.mlp(grouped)  # (B, S, K, C)
        inv = 1.0 / gather_points(density, idx)  # (B, S, K)
        scale = self.density_net((inv / inv.amax(dim=-1, keepdim=True)).unsqueeze(-1))
        weights = self.weight_net(rel)  # (B, S, K, W)
        out = torch.matmul((grouped * scale).transpose(-1, -2), weights)  # (B, S, C, W)
        b, s = out.shape[:2]
        out = out.reshape(b * s, -1)
        if self.training:
            out = self.bn(self.linear(out))
        else:
            out = _linear_bn(out, self.linear, self.bn)
        return torch.relu_(out).view(b, s, self.out_channels)


class PointDeconv(nn.Module):
    """PointDeconv: 3-NN interpolation from the coarser level, PointConv, skip connection.

    Following the PointConv segmentation network: the interpolated coarse features are
    convolved (``mlp[0]`` channels), concatenated with the fine level's own features and
    passed through a shared MLP (``mlp[1:]``).

    Args:
        in_channels: Channels of the coarse features.
        skip_channels: Channels of the fine level's features (0 for none).
        mlp: Output channels of the PointConv, then of each shared layer after the skip.
        weight_channels: Output channels of the PointConv weight net.
    """

    def __init__(
        self, in_channels: int, skip_channels: int, mlp: Sequence[int], weight_channels: int = 32
    ):
        super().__init__()
        self.conv = PointConv(in_channels, [], mlp[0], weight_channels=weight_channels)
        self.skip_channels = skip_channels
        self.post = SharedMLP(mlp[0] + skip_channels, mlp[1:])
        self.out_channels = self.post.out_channels

    def forward(
        self,
        xyz: Tensor,
        skip: Tensor | None,
        coarse_features: Tensor,
        interp_idx: Tensor,
        interp_weights: Tensor,
        idx: Tensor,
        density: Tensor,
    ) -> Tensor:
        """Bring coarse features up to the points ``xyz``.

        Args:
            xyz: Fine coordinates, shape (B, N, 3).
            skip: Fine features from the encoder, shape (B, N, skip_channels), or None.
            coarse_features: Shape (B, S, in_channels).
            interp_idx: Nearest coarse points of each fine point, shape (B, N, 3).
            interp_weights: Their inverse-distance weights, shape (B, N, 3).
            idx: K neighbours of each fine point among the fine points, shape (B, N, K).
            density: Kernel density of each fine point, shape (B, N).

        Returns:
            Shape (B, N, out_channels).
        """
        up = interpolate(coarse_features, interp_idx, interp_weights)
        out = self.conv(xyz, up, xyz, idx, density)
        if skip is not None:
            out = torch.cat([out, skip], dim=-1)
        return self.post(out)
