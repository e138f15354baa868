"""Lossless native format: a NumPy ``.npz`` archive with one array per attribute.

Keys: ``xyz``, optional ``rgb`` / ``intensity`` / ``labels`` / ``instance``, ``field:<name>``
for each extra field (any shape and dtype) and ``meta_json`` with the JSON-serialisable meta.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.io._common import finish


def write_npz(cloud: PointCloud, path: str | os.PathLike[str]) -> Path:
    """Write every array of ``cloud`` uncompressed to exactly ``path``."""
    arrays = {k: v for k, v in cloud.attributes().items() if k not in cloud.fields}
    arrays.update({f"field:{k}": v for k, v in cloud.fields.items()})
    meta = {k: v for k, v in cloud.meta.items() if k not in ("path", "format")}
    arrays["meta_json"] = np.array(json.dumps(meta, default=str))
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return Path(path)


def read_npz(path: str | os.PathLike[str], **mapping) -> PointCloud:
    """Read a ``.npz`` written by :func:`write_npz` (or any with an ``xyz`` (N, 3) array)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise BadInputError(path, f"not a readable .npz archive ({exc})") from None
    if "xyz" not in data or data["xyz"].ndim != 2 or data["xyz"].shape[1] != 3:
        raise BadInputError(path, "the archive has no 'xyz' array of shape (N, 3)")
    meta = json.loads(str(data.pop("meta_json"))) if "meta_json" in data else {}
    for key in ("dropped_nonfinite", "nonfinite"):
        meta.pop(key, None)
    xyz = data.pop("xyz")
    n = xyz.shape[0]
    for k, v in data.items():
        if v.shape[:1] != (n,):
            raise BadInputError(path, f"array '{k}' has shape {v.shape}, expected {n} rows")
    fields = {k[len("field:") :]: v for k, v in data.items() if k.startswith("field:")}
    for k in data:
        if not k.startswith("field:") and k not in ("rgb", "intensity", "labels", "instance"):
            raise BadInputError(path, f"unknown array '{k}' in the archive")
    cloud = PointCloud(
        xyz=xyz,
        rgb=data.get("rgb"),
        intensity=data.get("intensity"),
        labels=data.get("labels"),
        instance=data.get("instance"),
        fields=fields,
        meta=meta,
    )
    return finish(path, "npz", cloud, mapping.get("labels_file"))
