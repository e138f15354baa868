"""Point classifiers to set beside the network: gradient boosting on hand-made point features,
and the paper's MPFH baseline.

A baseline scores each point on its own, from features made by hand rather than learnt. The
gradient-boosting baseline's features are:

- the scan's colour and intensity, each scaled by the scan's own median and spread
  (:func:`~pointcrack3d.features.robust_scale`: any scanner's units);
- their contrast to the point's surroundings: the point's value minus the mean over its
  :data:`~pointcrack3d.features.CONTRAST_K` nearest points (a crack is darker than the rock
  around it);
- the shape descriptors of :mod:`pointcrack3d.features` (curvature, linearity, offset from the
  local plane, relative density).

:func:`fit_gbm` fits scikit-learn's histogram gradient boosting on them. The fitted trees are
kept as plain arrays (:class:`TreeEnsemble`, a torch module of buffers) in the same model file as
a network, so ``detect``, ``calibrate``, ``evaluate`` and ``crossval`` run it as they run a
network, and loading it runs no code from the file (no pickle).

The MPFH baseline follows the paper's account of it (§IV-D): local surface histograms
(:func:`~pointcrack3d.baselines.fpfh.fpfh`, over the 16 nearest points) and the point's RGB,
classified by a small neural network (:class:`PointMLP`: two hidden layers of 64).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from pointcrack3d.baselines.gbm import (
    GBM_SETTINGS,
    TreeEnsemble,
    fit_gbm,
    point_feature_names,
    point_features,
)
from pointcrack3d.baselines.mpfh import MPFH_TRAINING, PointMLP, fit_mpfh, mpfh_features
from pointcrack3d.cloud import PointCloud
from pointcrack3d.config import Config, config_to_dict
from pointcrack3d.errors import BadInputError

#: The baselines :func:`train_baseline` fits.
BASELINES = ("gbm", "mpfh")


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
    rows = [tr for tr, _ in splits]  # features of the whole scans, taken at these points
    if kind not in BASELINES:
        raise BadInputError(None, f"unknown baseline {kind!r}; known: {list(BASELINES)}")
    model = fit_gbm(clouds, config, rows) if kind == "gbm" else fit_mpfh(clouds, config, rows)
    meta = {
        "trained_on": [str(c.meta.get("path", "<memory>")) for c in clouds],
        "train_points": int(sum(len(r) for r in rows)),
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


__all__ = [
    "BASELINES",
    "PointMLP",
    "TreeEnsemble",
    "fit_gbm",
    "fit_mpfh",
    "mpfh_features",
    "point_feature_names",
    "point_features",
    "train_baseline",
]
