"""E57 reader (pye57, the optional ``e57`` extra). Read only.

Every scan in the file is read, brought into the file's common frame with its pose (rotation
quaternion and translation) and appended in scan order. Spherical scans are converted to
Cartesian. Points whose ``cartesianInvalidState`` / ``sphericalInvalidState`` is non-zero are
dropped and counted in ``meta["dropped_invalid"]``. ``intensity`` and ``colorRed/Green/Blue``
become intensity and rgb (16-bit colour scaled to 8 bit); other per-point fields present in
every scan (``rowIndex``, ``timeStamp``, ...) are kept; with several scans a ``scan_index``
field (int32, 0-based) says which scan each point came from.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError, MissingDependencyError
from pointcrack3d.io._common import assemble

_COORDS = ("cartesianX", "cartesianY", "cartesianZ", "sphericalRange", "sphericalAzimuth",
           "sphericalElevation")  # fmt: skip
_INVALID = ("cartesianInvalidState", "sphericalInvalidState")


def _quaternion_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _scan_xyz(raw: dict[str, np.ndarray]) -> np.ndarray:
    if "cartesianX" in raw:
        return np.column_stack([raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]]).astype(
            np.float64
        )
    r = raw["sphericalRange"].astype(np.float64)
    az = raw["sphericalAzimuth"].astype(np.float64)
    el = raw["sphericalElevation"].astype(np.float64)
    return np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                            r * np.sin(el)])  # fmt: skip


def read_e57(path: str | os.PathLike[str], **mapping) -> PointCloud:
    """Read every scan of an E57 file, poses applied, into one PointCloud.

    Args:
        path: The ``.e57`` file.
        **mapping: Field choices passed on to :func:`pointcrack3d.io._common.assemble`.

    Raises:
        MissingDependencyError: pye57 is not installed.
        BadInputError: Not a readable E57 file, a scan without coordinates, no points.
    """
    try:
        import pye57
    except ImportError:
        raise MissingDependencyError("pye57", "e57") from None
    path = Path(path)
    try:
        e57 = pye57.E57(str(path))
    except Exception as exc:  # libE57 raises its own exception types
        raise BadInputError(path, f"not a readable E57 file ({exc})") from None
    scans, dropped = [], 0
    try:
        for i in range(e57.scan_count):
            header = e57.get_header(i)
            raw = e57.read_scan_raw(i, ignore_unsupported_fields=True)
            if not (
                {"cartesianX", "cartesianY", "cartesianZ"} <= set(raw)
                or {"sphericalRange", "sphericalAzimuth", "sphericalElevation"} <= set(raw)
            ):
                raise BadInputError(path, f"scan {i} has no cartesian or spherical coordinates")
            xyz = _scan_xyz(raw)
            valid = np.ones(len(xyz), dtype=bool)
            for key in _INVALID:
                if key in raw:
                    valid &= raw[key] == 0
            if header.has_pose():
                rot = _quaternion_matrix(np.asarray(header.rotation))
                xyz = xyz @ rot.T + np.asarray(header.translation, dtype=np.float64)
            rest = {k: v for k, v in raw.items() if k not in _COORDS and k not in _INVALID}
            if e57.scan_count > 1:
                rest["scan_index"] = np.full(len(xyz), i, dtype=np.int32)
            dropped += int(len(valid) - np.count_nonzero(valid))
            scans.append((xyz[valid], {k: v[valid] for k, v in rest.items()}))
    except BadInputError:
        raise
    except Exception as exc:
        raise BadInputError(path, f"corrupt E57 data ({exc})") from None
    finally:
        e57.close()
    if not scans:
        raise BadInputError(path, "the E57 file has no scans")
    common = set(scans[0][1])
    for _, rest in scans[1:]:
        common &= set(rest)
    xyz = np.concatenate([s[0] for s in scans])
    columns = {k: np.concatenate([s[1][k] for s in scans]) for k in scans[0][1] if k in common}
    rgb = None
    if {"colorRed", "colorGreen", "colorBlue"} <= set(columns):
        rgb = np.column_stack([columns.pop(f"color{c}") for c in ("Red", "Green", "Blue")])
    meta = {"dropped_invalid": dropped, "e57_scans": len(scans)}
    return assemble(path, "e57", columns, xyz=xyz, rgb=rgb, meta=meta, **mapping)
