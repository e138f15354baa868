"""The paper's MPFH baseline: point feature histograms and RGB into a small neural network
(see :mod:`pointcrack3d.baselines`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from pointcrack3d.baselines.gbm import _CHUNK, training_rows
from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config
from pointcrack3d.errors import BadInputError


def mpfh_features(cloud: PointCloud) -> np.ndarray:
    """(N, 33 + 3) float32: FPFH over the 16 nearest points, and RGB / 255.

    Raises:
        BadInputError: The cloud has no colour.
    """
    from pointcrack3d.baselines.fpfh import fpfh

    if cloud.rgb is None:
        raise BadInputError(
            cloud.meta.get("path"), "the MPFH baseline needs colour (rgb) and the cloud has none"
        )
    rgb = cloud.rgb / 255.0
    return np.concatenate([fpfh(cloud.xyz, MPFH_K), rgb], axis=1).astype(np.float32)


#: Neighbours of the MPFH baseline's histograms, its hidden layers and its training.
MPFH_K = 16
MPFH_HIDDEN = 64
MPFH_TRAINING = {"epochs": 20, "batch_size": 2048, "lr": 1e-3, "max_points": 500_000}


class PointMLP(torch.nn.Module):
    """The MPFH baseline's classifier: standardised features, two hidden ReLU layers, one logit.
    A point classifier (``pointwise``): :meth:`cloud_probs` scores every point of a cloud."""

    pointwise = True

    def __init__(self, n_features: int, hidden: int = MPFH_HIDDEN) -> None:
        super().__init__()
        self.hparams = {"kind": "mpfh", "n_features": int(n_features), "hidden": int(hidden)}
        self.register_buffer("mean", torch.zeros(n_features))
        self.register_buffer("scale", torch.ones(n_features))
        self.net = torch.nn.Sequential(
            torch.nn.Linear(n_features, hidden), torch.nn.ReLU(),
            torch.nn.Linear(hidden, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 1),
        )  # fmt: skip

    @classmethod
    def from_hparams(cls, hparams: dict[str, Any]) -> PointMLP:
        return cls(hparams["n_features"], hparams["hidden"])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.scale).squeeze(-1)

    def cloud_probs(self, cloud: PointCloud, descriptor_spacing: float | None) -> np.ndarray:
        """(N,) float32 crack probability of every point of ``cloud``."""
        x = torch.from_numpy(mpfh_features(cloud)).to(self.mean.device)
        with torch.inference_mode():
            probs = [torch.sigmoid(self(x[i : i + _CHUNK])) for i in range(0, len(x), _CHUNK)]
        return torch.cat(probs).cpu().numpy().astype(np.float32)


def fit_mpfh(clouds: Sequence[PointCloud], config: Config, rows=None) -> PointMLP:
    """The MPFH baseline fitted on labelled ``clouds`` at the points ``rows`` (per cloud,
    indices; None: all) (Adam, binary cross-entropy)."""
    t = MPFH_TRAINING
    x, y = training_rows(clouds, rows, config.train.seed, mpfh_features, t["max_points"])
    if y.all() or not y.any():
        raise BadInputError(None, "the training scans need both crack and surface points")
    torch.manual_seed(config.train.seed)
    model = PointMLP(x.shape[1])
    model.mean.copy_(torch.from_numpy(x.mean(axis=0)))
    model.scale.copy_(torch.from_numpy(np.maximum(x.std(axis=0), 1e-6)))
    xt, yt = torch.from_numpy(x), torch.from_numpy(y.astype(np.float32))
    optim = torch.optim.Adam(model.parameters(), lr=t["lr"])
    gen = torch.Generator().manual_seed(config.train.seed)
    for _ in range(t["epochs"]):
        for batch in torch.randperm(len(xt), generator=gen).split(t["batch_size"]):
            loss = torch.nn.functional.binary_cross_entropy_with_logits(model(xt[batch]), yt[batch])
            optim.zero_grad()
            loss.backward()
            optim.step()
    return model.eval()
