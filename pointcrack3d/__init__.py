"""PointCrack3D: crack detection, counting and measurement in coloured LIDAR scans of rock.

The public verbs, one per pipeline stage::

    import pointcrack3d as pc

    cloud = pc.read_cloud("scan.laz")
    model = pc.load_model()                         # the shipped default model
    result = pc.detect_cloud(cloud, model)          # probs, crack_ids, one measure per crack
    pc.write_cloud(cloud.with_fields(crack_prob=result.probs), "out.laz")

    run = pc.train_model(clouds, pc.load_config(None), "runs/mine")   # labelled scans
    tuned = pc.calibrate_model(pc.load_model(run), labelled, config)  # choose detection values
    base = pc.train_baseline(clouds, config, "runs/gbm", kind="gbm")  # a baseline beside it
    rows = pc.crossval(clouds, config, "cv/net")                      # leave one scan out
    rows, tables = pc.evaluate_clouds(labelled_outputs)               # score detect's outputs
    scene = pc.make_scene("tiny", seed=0)                             # a simulated scan

Heavy modules (torch, numba) load on first use of a verb that needs them.
"""

from __future__ import annotations

import importlib
from typing import Any

from pointcrack3d.cloud import PointCloud, concatenate
from pointcrack3d.config import Config, DetectConfig, DetectionParams, load_config
from pointcrack3d.errors import BadInputError, PointCrackError

__version__ = "0.1.0"

#: Public name -> module that defines it.
_VERBS = {
    "read_cloud": "pointcrack3d.io",
    "write_cloud": "pointcrack3d.io",
    "make_scene": "pointcrack3d.synth",
    "tile_cloud": "pointcrack3d.tiling",
    "load_model": "pointcrack3d.model.file",
    "save_model": "pointcrack3d.model.file",
    "default_model_path": "pointcrack3d.model.file",
    "predict_cloud": "pointcrack3d.detect",
    "detect_cloud": "pointcrack3d.detect",
    "train_model": "pointcrack3d.train",
    "calibrate_model": "pointcrack3d.calibrate",
    "train_baseline": "pointcrack3d.baselines",
    "crossval": "pointcrack3d.crossval",
    "cluster_cracks": "pointcrack3d.cluster",
    "measure_cracks": "pointcrack3d.measure",
    "point_metrics": "pointcrack3d.metrics",
    "crack_metrics": "pointcrack3d.metrics",
    "evaluate_clouds": "pointcrack3d.evaluate",
    "evaluate_detection": "pointcrack3d.evaluate",
}

__all__ = [
    "BadInputError", "Config", "DetectConfig", "DetectionParams", "PointCloud", "PointCrackError",
    "__version__", "concatenate", "load_config", *_VERBS,
]  # fmt: skip


def __getattr__(name: str) -> Any:
    if name in _VERBS:
        return getattr(importlib.import_module(_VERBS[name]), name)
    raise AttributeError(f"module 'pointcrack3d' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
