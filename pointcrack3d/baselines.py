"""Point classifiers to set beside the network: gradient boosting on hand-made point features,
and the paper's MPFH baseline.

A baseline scores each point on its own, from features made by hand rather than learnt. The
gradient-boosting baseline's features are:

- the scan's colour and intensity, each scaled by the scan's own median and spread
  (:func:`~pointcrack3d.features.robust_scale`: any scanner's units);
- their contrast to the point's surroundings: the point's value minus the mean over its
  :data:`CONTRAST_K` nearest points (a crack is darker than the rock around it);
- the shape descriptors of :mod:`pointcrack3d.features` (curvature, linearity, offset from the
  local plane, relative density).

:func:`fit_gbm` fits scikit-learn's histogram gradient boosting on them. The fitted trees are
kept as plain arrays (:class:`TreeEnsemble`, a torch module of buffers) in the same model file as
a network, so ``detect``, ``calibrate``, ``evaluate`` and ``crossval`` run it as they run a
network, and loading it runs no code from the file (no pickle).

The MPFH baseline follows the paper's account of it (§IV-D): local surface histograms
(:func:`~pointcrack3d.fpfh.fpfh`, over the 16 nearest points) and the point's RGB, classified
by a small neural network (:class:`PointMLP`: two hidden layers of 64).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numba
import numpy as np
import torch

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config, config_to_dict
from pointcrack3d.errors import BadInputError, MissingDependencyError

#: Neighbourhoods (k nearest points, the point included) the contrast columns are taken over.
CONTRAST_K = (16, 64)
#: Training points are an even sample of at most this many from the training scans.
MAX_TRAIN_POINTS = 2_000_000
#: Gradient boosting's settings (scikit-learn's HistGradientBoostingClassifier).
GBM_SETTINGS = {
    "max_iter": 300,
    "learning_rate": 0.1,
    "max_leaf_nodes": 31,
    "early_stopping": True,
    "validation_fraction": 0.1,
    "n_iter_no_change": 20,
}
_CHUNK = 65536
#: The baselines :func:`train_baseline` fits.
BASELINES = ("gbm", "mpfh")


def point_feature_names(features: Sequence[str]) -> list[str]:
    """The names of :func:`point_features`' columns for a model's ``features``."""
    from pointcrack3d.features import DESCRIPTOR_NAMES, column_names

    own = column_names([f for f in features if f != "local"])
    names = list(own)
    for k in CONTRAST_K:
        names += [f"{name}_contrast_{k}" for name in own]
    if "local" in features:
        names += list(DESCRIPTOR_NAMES)
    return names


def point_features(
    cloud: PointCloud, features: Sequence[str], descriptor_spacing: float | None = None
) -> np.ndarray:
    """(N, C) float32 hand-made features of every point, columns :func:`point_feature_names`."""
    from pykdtree.kdtree import KDTree

    from pointcrack3d.features import cloud_features, local_descriptors

    colour = [f for f in features if f != "local"]
    own = cloud_features(cloud, colour, scan_scaling="robust") if colour else None
    columns = []
    if own is not None:
        columns.append(own)
        xyz = np.ascontiguousarray(cloud.xyz - cloud.xyz.min(axis=0))
        k_max = min(max(CONTRAST_K), len(xyz))
        tree = KDTree(xyz)
        contrast = [np.empty_like(own) for _ in CONTRAST_K]
        for lo in range(0, len(xyz), _CHUNK):
            _, idx = tree.query(xyz[lo : lo + _CHUNK], k=k_max)
            idx = np.asarray(idx, np.int64).reshape(-1, k_max)
            for out, k in zip(contrast, CONTRAST_K, strict=True):
                near = own[idx[:, : min(k, k_max)]].mean(axis=1)
                out[lo : lo + _CHUNK] = own[lo : lo + _CHUNK] - near
        columns += contrast
    if "local" in features:
        columns.append(local_descriptors(cloud.xyz, descriptor_spacing))
    if not columns:
        raise BadInputError(None, "a point classifier needs at least one feature")
    return np.concatenate(columns, axis=1).astype(np.float32)


@numba.njit(cache=True, parallel=True)
def _forest(
    x, roots, feature, threshold, left, right, missing_left, value, base, out
):  # pragma: no cover
    """Raw score of each row of ``x``: ``base`` plus the leaf value of every tree."""
    for i in numba.prange(x.shape[0]):
        s = base
        for t in range(roots.size):
            node = roots[t]
            while left[node] >= 0:
                v = x[i, feature[node]]
                if np.isnan(v):
                    node = left[node] if missing_left[node] else right[node]
                elif v <= threshold[node]:
                    node = left[node]
                else:
                    node = right[node]
            s += value[node]
        out[i] = s


class TreeEnsemble(torch.nn.Module):
    """Boosted trees as arrays: per node its feature, threshold, children (-1 at a leaf),
    where a missing value goes, and its value; per tree its root. The probability of a row is
    the logistic of ``base`` plus its leaf in every tree.

    A point classifier (``pointwise``): :meth:`cloud_probs` scores every point of a cloud.
    """

    pointwise = True

    def __init__(self, n_nodes: int, n_trees: int, n_features: int, features, base=0.0) -> None:
        super().__init__()
        self.hparams = {"kind": "gbm", "n_nodes": int(n_nodes), "n_trees": int(n_trees),
                        "n_features": int(n_features), "features": list(features),
                        "base": float(base)}  # fmt: skip
        for name, dtype in (("feature", torch.int32), ("left", torch.int32),
                            ("right", torch.int32), ("missing_left", torch.uint8)):  # fmt: skip
            self.register_buffer(name, torch.zeros(n_nodes, dtype=dtype))
        self.register_buffer("threshold", torch.zeros(n_nodes, dtype=torch.float64))
        self.register_buffer("value", torch.zeros(n_nodes, dtype=torch.float64))
        self.register_buffer("roots", torch.zeros(n_trees, dtype=torch.int64))

    @classmethod
    def from_hparams(cls, hparams: dict[str, Any]) -> TreeEnsemble:
        h = hparams
        return cls(h["n_nodes"], h["n_trees"], h["n_features"], h["features"], h["base"])

    @classmethod
    def from_sklearn(cls, est, features: Sequence[str]) -> TreeEnsemble:
        """The trees of a fitted binary ``HistGradientBoostingClassifier`` (numeric features)."""
        trees = [predictors[0].nodes for predictors in est._predictors]
        sizes = np.array([len(t) for t in trees], np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        nodes = np.concatenate(trees)
        base = float(np.asarray(est._baseline_prediction).reshape(-1)[0])
        model = cls(len(nodes), len(trees), est.n_features_in_, features, base)
        shift = np.repeat(offsets, sizes)
        leaf = nodes["is_leaf"].astype(bool)
        left = np.where(leaf, -1, nodes["left"].astype(np.int64) + shift)
        right = np.where(leaf, -1, nodes["right"].astype(np.int64) + shift)
        arrays = {"feature": nodes["feature_idx"], "left": left, "right": right,
                  "missing_left": nodes["missing_go_to_left"], "threshold": nodes["num_threshold"],
                  "value": nodes["value"], "roots": offsets}  # fmt: skip
        for name, values in arrays.items():
            buf = getattr(model, name)
            buf.copy_(torch.from_numpy(np.asarray(values).astype(buf.numpy().dtype)))
        return model

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        """(N,) probability of the positive class for (N, n_features) rows."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.hparams["n_features"]:
            raise BadInputError(
                None, f"features have shape {x.shape}, trees need {self.hparams['n_features']}"
            )
        raw = np.empty(len(x))
        names = ("roots", "feature", "threshold", "left", "right", "missing_left", "value")
        arrays = [getattr(self, k).cpu().numpy() for k in names]
        _forest(x, *arrays, self.hparams["base"], raw)
        return 1.0 / (1.0 + np.exp(-raw))

    def cloud_probs(self, cloud: PointCloud, descriptor_spacing: float | None) -> np.ndarray:
        """(N,) float32 crack probability of every point of ``cloud``."""
        feats = point_features(cloud, self.hparams["features"], descriptor_spacing)
        return self.predict_proba(feats).astype(np.float32)

    def forward(self, *args):  # pragma: no cover - no tiles: see cloud_probs
        raise TypeError("a point classifier scores whole clouds: use cloud_probs")


def mpfh_features(cloud: PointCloud) -> np.ndarray:
    """(N, 33 + 3) float32: FPFH over the 16 nearest points, and RGB / 255 (0 without)."""
    from pointcrack3d.fpfh import fpfh

    rgb = np.zeros((len(cloud), 3)) if cloud.rgb is None else cloud.rgb / 255.0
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
        x = torch.from_numpy(mpfh_features(cloud))
        with torch.inference_mode():
            probs = [torch.sigmoid(self(x[i : i + _CHUNK])) for i in range(0, len(x), _CHUNK)]
        return torch.cat(probs).numpy().astype(np.float32)


def fit_mpfh(clouds: Sequence[PointCloud], config: Config) -> PointMLP:
    """The MPFH baseline fitted on labelled ``clouds`` (Adam, binary cross-entropy)."""
    t = MPFH_TRAINING
    x, y = _training_rows(clouds, config.train.seed, mpfh_features, t["max_points"])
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


def _training_rows(clouds: Sequence[PointCloud], seed: int, make, max_points: int):
    """Features (``make(cloud)``) and labels of an even random sample of the clouds' points."""
    feats, labels = [], []
    total = sum(len(c) for c in clouds)
    keep = min(1.0, max_points / max(total, 1))
    rng = np.random.default_rng(seed)
    for cloud in clouds:
        f = make(cloud)
        take = rng.random(len(cloud)) < keep
        feats.append(f[take])
        labels.append(cloud.labels[take] > 0)
    return np.concatenate(feats), np.concatenate(labels)


def fit_gbm(clouds: Sequence[PointCloud], config: Config) -> TreeEnsemble:
    """Gradient-boosted trees on :func:`point_features` of labelled ``clouds``."""
    try:
        from sklearn.ensemble import HistGradientBoostingClassifier
    except ImportError:
        raise MissingDependencyError("scikit-learn", "baselines") from None
    features, spacing = config.model.features, config.tile.descriptor_spacing
    x, y = _training_rows(
        clouds, config.train.seed, lambda c: point_features(c, features, spacing), MAX_TRAIN_POINTS
    )
    if y.all() or not y.any():
        raise BadInputError(None, "the training scans need both crack and surface points")
    est = HistGradientBoostingClassifier(**GBM_SETTINGS, random_state=config.train.seed)
    est.fit(x, y)
    model = TreeEnsemble.from_sklearn(est, features)
    check = x[:: max(1, len(x) // 2000)]
    if not np.allclose(model.predict_proba(check), est.predict_proba(check)[:, 1], atol=1e-6):
        raise RuntimeError("the trees read from scikit-learn do not reproduce its predictions")
    return model


def train_baseline(
    clouds: Sequence[PointCloud], config: Config, out_dir: str | Path, kind: str = "gbm"
) -> Path:
    """Fit a baseline ("gbm" or "mpfh") on the training parts of ``clouds`` (split as a
    network's run is, :func:`~pointcrack3d.dataset.split_scans`), choose its detection values
    on the validation parts (:func:`~pointcrack3d.calibrate.calibrate_detection`), and write
    ``out_dir/model.safetensors`` and ``out_dir/config.yaml``."""
    from dataclasses import replace

    from pointcrack3d.calibrate import calibrate_detection
    from pointcrack3d.config import save_config
    from pointcrack3d.dataset import split_scans, validation_clouds, with_instances
    from pointcrack3d.model.file import ModelBundle, save_model

    out = Path(out_dir)
    for cloud in clouds:
        if cloud.labels is None:
            raise BadInputError(cloud.meta.get("path"), "training needs crack labels")
    clouds = [with_instances(c) for c in clouds]
    splits = split_scans(clouds, config)
    parts = [c.subset(tr) for c, (tr, _) in zip(clouds, splits, strict=True)]
    if kind not in BASELINES:
        raise BadInputError(None, f"unknown baseline {kind!r}; known: {list(BASELINES)}")
    model = fit_gbm(parts, config) if kind == "gbm" else fit_mpfh(parts, config)
    meta = {
        "trained_on": [str(c.meta.get("path", "<memory>")) for c in clouds],
        "train_points": int(sum(len(p) for p in parts)),
        "config": config_to_dict(config),
        "settings": GBM_SETTINGS if kind == "gbm" else MPFH_TRAINING,
    }
    bundle = ModelBundle(model, tuple(config.model.features), {"scan_scaling": "robust"},
                         config.tile, meta=meta)  # fmt: skip
    val = validation_clouds(clouds, config, splits)
    if val:
        params, record = calibrate_detection(bundle, val, config)
        bundle = replace(bundle, detection=params, meta={**meta, "calibration": record})
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.yaml")
    return save_model(bundle, out / "model.safetensors", overwrite=True)
