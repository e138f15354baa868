"""Gradient boosting on hand-made point features: the features, the trees kept as arrays,
and their fit (see :mod:`pointcrack3d.baselines`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numba
import numpy as np
import torch

from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config
from pointcrack3d.errors import BadInputError, MissingDependencyError, PointCrackError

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


def _cloud_feature_names(features: Sequence[str]) -> list[str]:
    """The :func:`~pointcrack3d.features.cloud_features` names a model's ``features`` give:
    its colour and intensity, their contrast columns, and "local"."""
    from pointcrack3d.features import channels

    own = list(channels(features))
    names = own + [f"{name}_contrast" for name in own]
    return names + ["local"] if "local" in features else names


def point_feature_names(features: Sequence[str]) -> list[str]:
    """The names of :func:`point_features`' columns for a model's ``features``."""
    from pointcrack3d.features import column_names

    return column_names(_cloud_feature_names(features))


def _columns_before(features: Sequence[str]) -> list[str]:
    """The columns of files written before they were recorded: each channel, then all of
    them less their mean over 16, then over 64 points, then the shape descriptors."""
    from pointcrack3d.features import CONTRAST_K, DESCRIPTOR_NAMES, column_names

    own = column_names([f for f in features if f in ("rgb", "intensity")])
    names = own + [f"{name}_contrast_{k}" for k in CONTRAST_K for name in own]
    return names + list(DESCRIPTOR_NAMES) if "local" in features else names


def point_features(
    cloud: PointCloud, features: Sequence[str], descriptor_spacing: float | None = None
) -> np.ndarray:
    """(N, C) float32 hand-made features of every point, columns :func:`point_feature_names`:
    colour and intensity scaled per scan, their contrast to the nearest points, and the shape
    descriptors (:func:`~pointcrack3d.features.cloud_features`)."""
    from pointcrack3d.features import cloud_features

    names = _cloud_feature_names(features)
    if not names:
        raise BadInputError(None, "a point classifier needs at least one feature")
    return cloud_features(cloud, names, descriptor_spacing, scan_scaling="robust")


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
                        "columns": point_feature_names(features), "base": float(base)}  # fmt: skip
        for name, dtype in (("feature", torch.int32), ("left", torch.int32),
                            ("right", torch.int32), ("missing_left", torch.uint8)):  # fmt: skip
            self.register_buffer(name, torch.zeros(n_nodes, dtype=dtype))
        self.register_buffer("threshold", torch.zeros(n_nodes, dtype=torch.float64))
        self.register_buffer("value", torch.zeros(n_nodes, dtype=torch.float64))
        self.register_buffer("roots", torch.zeros(n_trees, dtype=torch.int64))

    @classmethod
    def from_hparams(cls, hparams: dict[str, Any]) -> TreeEnsemble:
        h = hparams
        model = cls(h["n_nodes"], h["n_trees"], h["n_features"], h["features"], h["base"])
        columns = h.get("columns") or _columns_before(h["features"])  # files without the list
        if columns != model.hparams["columns"]:  # trees index the columns by position
            raise ValueError(
                f"its trees were fitted on feature columns {columns}, this release makes "
                f"{model.hparams['columns']}: train the model again"
            )
        return model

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


def training_rows(clouds: Sequence[PointCloud], rows, seed: int, make, max_points: int):
    """Features and labels of an even random sample of the points ``rows`` (per cloud, indices;
    None: every point) of the clouds. The features (``make(cloud)``) are made on the whole
    cloud, as detection makes them, and then taken at those points."""
    rows = [np.arange(len(c)) for c in clouds] if rows is None else rows
    feats, labels = [], []
    total = sum(len(r) for r in rows)
    keep = min(1.0, max_points / max(total, 1))
    rng = np.random.default_rng(seed)
    for cloud, index in zip(clouds, rows, strict=True):
        f = make(cloud)
        take = np.asarray(index)[rng.random(len(index)) < keep]
        feats.append(f[take])
        labels.append(cloud.labels[take] > 0)
    return np.concatenate(feats), np.concatenate(labels)


def fit_gbm(clouds: Sequence[PointCloud], config: Config, rows=None) -> TreeEnsemble:
    """Gradient-boosted trees on :func:`point_features` of labelled ``clouds``, at the points
    ``rows`` (per cloud, indices; None: all)."""
    try:
        from sklearn.ensemble import HistGradientBoostingClassifier
    except ImportError:
        raise MissingDependencyError("scikit-learn", "baselines") from None
    features, spacing = config.model.features, config.tile.descriptor_spacing
    x, y = training_rows(
        clouds,
        rows,
        config.train.seed,
        lambda c: point_features(c, features, spacing),
        MAX_TRAIN_POINTS,
    )
    if y.all() or not y.any():
        raise BadInputError(None, "the training scans need both crack and surface points")
    est = HistGradientBoostingClassifier(**GBM_SETTINGS, random_state=config.train.seed)
    est.fit(x, y)
    check = x[:: max(1, len(x) // 2000)]
    try:  # scikit-learn's tree arrays are not public API: check that they read back right
        model = TreeEnsemble.from_sklearn(est, features)
        same = np.allclose(model.predict_proba(check), est.predict_proba(check)[:, 1], atol=1e-6)
    except (AttributeError, KeyError, IndexError, ValueError, TypeError):
        same = False
    if not same:
        import sklearn

        raise PointCrackError(
            f"the trees of scikit-learn {sklearn.__version__} could not be read back (made "
            "with 1.4-1.9): install an earlier scikit-learn for the gbm baseline"
        )
    return model
