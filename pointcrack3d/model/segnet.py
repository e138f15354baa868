"""The PointConv segmentation network of the paper (§III-B, Fig. 2).

Four encoder levels (PointConv, K = ``k_encoder``, density radii ``radii``), four decoder
levels (PointDeconv, K = ``k_decoder``), then Dense(128) + dropout + Dense(1). Channel widths
follow the PointConv segmentation network, multiplied by ``width``; the weight net keeps its
32 channels at every width.

Level sizes for a tile of N points: ``min(c_l, N, ceil(c_l * N / c_0))`` for the configured
``n_centroids`` c_0..c_3, so a 2048-point tile gives 2048/512/128/32 and a 256-point tile
256/64/16/4. A level as large as its input keeps every point in order (no sampling); smaller
levels come from :func:`~pointcrack3d.model.ops.farthest_point_sample`. The kernel density of
a level's points (bandwidth = radius) is taken over its ``k_encoder`` nearest points of the
same level that lie within the radius, so the encoder and the decoder at a level share it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from pointcrack3d.config import ModelConfig, config_from_dict, config_to_dict
from pointcrack3d.errors import BadInputError, ConfigError
from pointcrack3d.features import FEATURE_COLUMNS
from pointcrack3d.model import ops
from pointcrack3d.model.layers import PointConv, PointDeconv, SharedMLP

# PointConv segmentation network (ScanNet model of Wu et al.), before the width multiplier.
ENCODER_MLPS = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512))
DECODER_MLPS = ((128, 128, 128), (256, 128), (256, 256), (512, 512))  # finest level first
HEAD_CHANNELS = 128
WEIGHT_CHANNELS = 32


def feature_channels(features: Sequence[str]) -> int:
    """Input channels of a feature list beside xyz: "rgb" 3, "intensity" 1, "local" 7.

    Raises:
        ConfigError: For a name that is not a known feature.
    """
    if isinstance(features, str):
        features = (features,)
    total = 0
    for name in features:
        if name not in FEATURE_COLUMNS:
            raise ConfigError(f"unknown input feature {name!r}; known: {sorted(FEATURE_COLUMNS)}")
        total += FEATURE_COLUMNS[name]
    return total


def level_sizes(n_points: int, n_centroids: Sequence[int]) -> list[int]:
    """Points kept at each encoder level for a tile of ``n_points`` (see module docstring)."""
    c0 = n_centroids[0]
    return [max(1, min(c, n_points, math.ceil(c * n_points / c0))) for c in n_centroids]


@dataclass
class Level:
    """Index work for one resolution level, computed once per forward pass, without gradient.

    Attributes:
        xyz: Coordinates of the level's points, shape (B, M, 3).
        sample: Indices into the previous level (None: the same points in the same order).
        neighbours: Each point's nearest points of the same level, nearest first, (B, M, K).
        density: Kernel density per point at this level's radius, shape (B, M).
        interp: Interpolation (idx, weights) of this level's points from the next coarser one.
    """

    xyz: Tensor
    sample: Tensor | None
    neighbours: Tensor | None = None
    density: Tensor | None = None
    interp: tuple[Tensor, Tensor] | None = None


def _scaled(channels: Sequence[int], width: float) -> list[int]:
    return [max(1, round(c * width)) for c in channels]


class PointConvSegNet(nn.Module):
    """Per-point crack logits from a batch of tiles (paper §III-B, Fig. 2).

    Args:
        in_features: Feature channels beside xyz (0 for xyz only); see :func:`feature_channels`.
        config: Architecture; ``config.features`` is recorded but ``in_features`` decides.
        pos_fraction: Share p of crack points in the training data; the last bias starts at
            ``log(p / (1 - p)) = log(Npos / Nneg)`` (None: 0).
    """

    def __init__(
        self,
        in_features: int,
        config: ModelConfig = ModelConfig(),  # noqa: B008 - frozen dataclass
        pos_fraction: float | None = None,
    ):
        super().__init__()
        _check_config(in_features, config, pos_fraction)
        self.in_features = in_features
        self.config = config
        self.pos_fraction = pos_fraction
        w = config.width
        enc_mlps = [_scaled(m, w) for m in ENCODER_MLPS]
        dec_mlps = [_scaled(m, w) for m in DECODER_MLPS]
        self.encoders = nn.ModuleList()
        c = in_features
        skips = []
        for mlp in enc_mlps:
            skips.append(c)
            self.encoders.append(PointConv(c, mlp[:-1], mlp[-1], WEIGHT_CHANNELS))
            c = mlp[-1]
        decoders = []
        for level in (3, 2, 1, 0):  # coarsest first; decoder `level` lands on level `level`
            dec = PointDeconv(c, skips[level], dec_mlps[level], WEIGHT_CHANNELS)
            decoders.append(dec)
            c = dec.out_channels
        self.decoders = nn.ModuleList(decoders)
        self.head = SharedMLP(c, [max(1, round(HEAD_CHANNELS * w))])
        self.dropout = nn.Dropout(config.dropout)
        self.classifier = nn.Linear(self.head.out_channels, 1)
        bias = 0.0 if pos_fraction is None else math.log(pos_fraction / (1.0 - pos_fraction))
        nn.init.constant_(self.classifier.bias, bias)

    @property
    def hparams(self) -> dict[str, Any]:
        """The architecture as a JSON-able dict; :meth:`from_hparams` rebuilds the network."""
        return {
            "in_features": self.in_features,
            "pos_fraction": self.pos_fraction,
            "config": config_to_dict(self.config),
        }

    @classmethod
    def from_hparams(cls, hparams: dict[str, Any]) -> PointConvSegNet:
        """Rebuild a network (fresh weights) from :attr:`hparams`."""
        try:
            config = config_from_dict({"model": hparams["config"]}, "hparams").model
            return cls(int(hparams["in_features"]), config, hparams.get("pos_fraction"))
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"model hparams are incomplete or malformed: {exc!r}") from None

    def plan(self, xyz: Tensor) -> list[Level]:
        """The index work of every level: sampling, kNN, density, interpolation weights.

        Args:
            xyz: Tile coordinates, shape (B, N, 3).

        Returns:
            Five levels: the input points, then the four encoder outputs.
        """
        cfg = self.config
        k = max(cfg.k_encoder, cfg.k_decoder)
        levels = [Level(xyz, None)]
        for size in level_sizes(xyz.shape[1], cfg.n_centroids):
            prev = levels[-1].xyz
            if size == prev.shape[1]:
                levels.append(Level(prev, None))
            else:
                sample = ops.farthest_point_sample(prev, size).to(xyz.device)
                levels.append(Level(ops.gather_points(prev, sample), sample))
        for i, level in enumerate(levels[:4]):
            if i > 0 and levels[i].sample is None:
                level.neighbours = levels[i - 1].neighbours
            else:
                level.neighbours = ops.knn(level.xyz, level.xyz, k).to(xyz.device)
            level.density = ops.kernel_density(
                level.xyz, level.neighbours[..., : cfg.k_encoder], cfg.radii[i]
            )
            level.interp = ops.interpolation_weights(level.xyz, levels[i + 1].xyz)
        return levels

    def forward(self, xyz: Tensor, features: Tensor | None = None) -> Tensor:
        """Crack logits per point.

        Args:
            xyz: Tile coordinates in [0, 1], shape (B, N, 3), float.
            features: Tile features in [0, 1], shape (B, N, in_features); None (or C = 0)
                for xyz only.

        Returns:
            Logits, shape (B, N); ``torch.sigmoid`` gives crack probabilities.
        """
        features = self._check_input(xyz, features)
        return self.forward_levels(self.plan(xyz), features)

    def forward_levels(self, levels: list[Level], features: Tensor | None) -> Tensor:
        """The network on precomputed :meth:`plan` output (for callers that reuse the plan)."""
        cfg = self.config
        feats: list[Tensor | None] = [features]
        for i, enc in enumerate(self.encoders):
            src, dst = levels[i], levels[i + 1]
            if dst.sample is None:
                idx = src.neighbours[..., : cfg.k_encoder]
            else:
                idx = ops.gather_points(src.neighbours[..., : cfg.k_encoder], dst.sample)
            feats.append(enc(src.xyz, feats[i], dst.xyz, idx, src.density))
        x = feats[4]
        for dec, i in zip(self.decoders, (3, 2, 1, 0), strict=True):
            lv = levels[i]
            x = dec(
                lv.xyz,
                feats[i],
                x,
                lv.interp[0],
                lv.interp[1],
                lv.neighbours[..., : cfg.k_decoder],
                lv.density,
            )
        x = self.dropout(self.head(x))
        return self.classifier(x).squeeze(-1)

    def _check_input(self, xyz: Tensor, features: Tensor | None) -> Tensor | None:
        if not isinstance(xyz, Tensor) or xyz.dim() != 3 or xyz.shape[-1] != 3:
            shape = tuple(xyz.shape) if isinstance(xyz, Tensor) else type(xyz).__name__
            raise BadInputError(None, f"xyz must be a (B, N, 3) tensor, got {shape}")
        if xyz.shape[0] < 1 or xyz.shape[1] < 1:
            raise BadInputError(None, f"xyz must hold at least one point, got {tuple(xyz.shape)}")
        if features is not None and features.dim() == 3 and features.shape[-1] == 0:
            features = None
        got = 0 if features is None else features.shape[-1]
        if features is not None and (features.dim() != 3 or features.shape[:2] != xyz.shape[:2]):
            raise BadInputError(
                None,
                f"features must have shape (B, N, C) = {tuple(xyz.shape[:2])} + (C,), "
                f"got {tuple(features.shape)}",
            )
        if got != self.in_features:
            raise BadInputError(
                None, f"the network takes {self.in_features} feature channel(s), got {got}"
            )
        return features


def _check_config(in_features: int, config: ModelConfig, pos_fraction: float | None) -> None:
    if in_features < 0:
        raise ConfigError(f"in_features must be >= 0, got {in_features}")
    if len(config.n_centroids) != 4 or len(config.radii) != 4:
        raise ConfigError(
            f"model.n_centroids and model.radii need 4 levels each, got "
            f"{list(config.n_centroids)} and {list(config.radii)}"
        )
    if any(c < 1 for c in config.n_centroids):
        raise ConfigError(f"model.n_centroids must be positive, got {list(config.n_centroids)}")
    if any(not r > 0 for r in config.radii):
        raise ConfigError(f"model.radii must be positive, got {list(config.radii)}")
    if config.k_encoder < 1 or config.k_decoder < 1:
        raise ConfigError(
            f"model.k_encoder and k_decoder must be >= 1, got {config.k_encoder}, "
            f"{config.k_decoder}"
        )
    if not config.width > 0:
        raise ConfigError(f"model.width must be positive, got {config.width}")
    if not 0 <= config.dropout < 1:
        raise ConfigError(f"model.dropout must be in [0, 1), got {config.dropout}")
    if pos_fraction is not None and not 0 < pos_fraction < 1:
        raise ConfigError(f"pos_fraction must be in (0, 1), got {pos_fraction}")
