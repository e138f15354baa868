"""PointCrack3D: crack detection, counting and measurement in coloured LIDAR scans of rock.

The public verbs, one per pipeline stage::

    cloud = read_cloud("scan.laz")
    bundle = load_model(default_model_path())
    detection = detect_cloud(cloud, bundle)           # probs, crack_ids, measured cracks
    write_cloud(cloud.with_fields(crack_prob=detection.probs), "out.laz")

Heavy modules (torch, numba) load on first use of a verb that needs them.
"""

from __future__ import annotations

import importlib
from typing import Any

from pointcrack3d.cloud import PointCloud, concatenate
from pointcrack3d.errors import BadInputError, PointCrackError

__version__ = "0.1.0"

#: Public name -> module that defines it.
_VERBS = {
    "read_cloud": "pointcrack3d.io",
    "write_cloud": "pointcrack3d.io",
    "make_scene": "pointcrack3d.synthetic",
    "iter_tiles": "pointcrack3d.tiling",
    "tile_cloud": "pointcrack3d.tiling",
    "merge_tile_probs": "pointcrack3d.merge",
    "PointConvSegNet": "pointcrack3d.model",
    "focal_loss": "pointcrack3d.losses",
    "train_model": "pointcrack3d.train",
    "load_model": "pointcrack3d.model_file",
    "save_model": "pointcrack3d.model_file",
    "default_model_path": "pointcrack3d.model_file",
    "ensemble_models": "pointcrack3d.model_file",
    "predict_cloud": "pointcrack3d.predict",
    "detect_cloud": "pointcrack3d.predict",
    "cluster_cracks": "pointcrack3d.cluster",
    "euclidean_clusters": "pointcrack3d.cluster",
    "split_traces": "pointcrack3d.cluster",
    "measure_cracks": "pointcrack3d.measure",
    "point_metrics": "pointcrack3d.metrics",
    "crack_metrics": "pointcrack3d.metrics",
    "evaluate_detection": "pointcrack3d.evaluate",
    "load_config": "pointcrack3d.config",
}

__all__ = [
    "BadInputError", "PointCloud", "PointCrackError", "__version__", "concatenate", *_VERBS,
]  # fmt: skip


def __getattr__(name: str) -> Any:
    if name in _VERBS:
        return getattr(importlib.import_module(_VERBS[name]), name)
    raise AttributeError(f"module 'pointcrack3d' has no attribute {name!r}")
