"""Shared helpers of the readers and writers: field-name lookup and cloud assembly.

Readers hand :func:`assemble` a dict of per-point columns under the file's own names; it picks
the standard attributes by the default name lists of :mod:`pointcrack3d.io` (or the caller's
explicit choice), converts them to the PointCloud dtypes, drops non-finite coordinates and
refuses an empty result.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import STANDARD_ATTRIBUTES, PointCloud
from pointcrack3d.errors import BadInputError

INTENSITY_NAMES = (
    "intensity",
    "scalar_intensity",
    "i",
    "reflectance",
    "scalar_scalar_field",
    "scalar_field",
)
LABEL_NAMES = (
    "label",
    "labels",
    "scalar_label",
    "scalar_labels",
    "class",
    "classification",
    "scalar_classification",
)
INSTANCE_NAMES = ("instance", "scalar_instance", "instance_id", "crack_id_true")
X_NAMES, Y_NAMES, Z_NAMES = ("x", "cartesianx"), ("y", "cartesiany"), ("z", "cartesianz")
RED_NAMES = ("red", "r", "colorred", "diffuse_red")
GREEN_NAMES = ("green", "g", "colorgreen", "diffuse_green")
BLUE_NAMES = ("blue", "b", "colorblue", "diffuse_blue")
#: Field names that mean "no such attribute" when given as a field choice.
NONE_CHOICE = ("none", "")

#: Refuse to allocate for a header that claims more than this many points (about 2.1 billion).
MAX_POINTS = 2**31 - 1


def check_input_path(path: str | os.PathLike[str]) -> Path:
    """Return ``path`` as a Path; raise :class:`BadInputError` if it is missing or a folder."""
    p = Path(path)
    if p.is_dir():
        raise BadInputError(p, "is a directory, expected a point-cloud file")
    if not p.exists():
        raise BadInputError(p, "no such file")
    return p


def check_count(path: Path, count: int, available: int, per_point: int, what: str) -> None:
    """Refuse a header count the file cannot hold, before anything is allocated.

    Args:
        path: The file, for the message.
        count: Points the header claims.
        available: Bytes left in the file for the body.
        per_point: Smallest number of bytes one point can take.
        what: Name of the header entry, for the message.
    """
    if count < 0 or count > MAX_POINTS:
        raise BadInputError(path, f"header {what} = {count} is out of range")
    if count * per_point > available:
        raise BadInputError(
            path,
            f"truncated or corrupt: header {what} = {count} needs at least "
            f"{count * per_point} bytes but only {available} bytes follow the header",
        )


def _find(columns: Mapping[str, np.ndarray], names: Sequence[str]) -> str | None:
    lower = {k.lower(): k for k in columns}
    for name in names:
        if name in lower:
            return lower[name]
    return None


def _choose(
    path: Path,
    columns: Mapping[str, np.ndarray],
    choice: str | None,
    defaults: Sequence[str],
    what: str,
) -> str | None:
    if choice is None:
        return _find(columns, defaults)
    if choice.lower() in NONE_CHOICE:
        return None
    if choice in columns:
        return choice
    found = _find(columns, [choice.lower()])
    if found is None:
        raise BadInputError(
            path, f"{what} field '{choice}' not found; the file has {sorted(columns)}"
        )
    return found


def to_int32(path: Path, values: np.ndarray, name: str) -> np.ndarray:
    """Integer view of a label-like column; floats must hold whole numbers."""
    if values.dtype.kind in "iub":
        if values.dtype.kind == "u" and values.dtype.itemsize >= 4 and values.size:
            if int(values.max()) > np.iinfo(np.int32).max:
                raise BadInputError(path, f"field '{name}' has values beyond int32")
        return values.astype(np.int32)
    finite = np.isfinite(values)
    if not finite.all() or not np.array_equal(values, np.round(values)):
        raise BadInputError(path, f"field '{name}' must hold whole numbers to be used as labels")
    return values.astype(np.int32)


def scale_rgb(rgb: np.ndarray, peak: float | None = None) -> np.ndarray:
    """Colour (N, 3) of any dtype to uint8.

    uint8 is kept; integers whose maximum is above 255 are taken as 16-bit and divided by 257
    (rounded); other integers are taken as 8-bit; floats whose maximum is at most 1 are taken
    as 0..1 and multiplied by 255, other floats as 0..255. ``peak``: the maximum to decide by
    (a chunk of a file passes the whole file's), default ``rgb``'s own.
    """
    if rgb.dtype == np.uint8:
        return rgb
    top = peak if peak is not None else float(rgb.max()) if rgb.size else 0.0
    if rgb.dtype.kind in "iu":
        if top > 255:
            return np.round(rgb.astype(np.float64) / 257.0).clip(0, 255).astype(np.uint8)
        return rgb.clip(0, 255).astype(np.uint8)
    f = rgb.astype(np.float64)
    if top <= 1.0:
        f = f * 255.0
    return np.round(np.nan_to_num(f)).clip(0, 255).astype(np.uint8)


def assemble(
    path: Path,
    fmt: str,
    columns: dict[str, np.ndarray],
    *,
    intensity_field: str | None = None,
    label_field: str | None = None,
    instance_field: str | None = None,
    labels_file: str | os.PathLike[str] | None = None,
    xyz: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
    meta: dict | None = None,
    rgb_peak: float | None = None,
    whole: bool = True,
) -> PointCloud:
    """Build a PointCloud from the file's columns by name (see the package docstring).

    Args:
        path: The file read, named in errors and stored in ``meta["path"]``.
        fmt: Format name for ``meta["format"]``.
        columns: Per-point 1-D arrays under the file's own names; consumed.
        intensity_field, label_field, instance_field: Explicit column choices (case-insensitive;
            "none" for no such attribute), or None for the default name lists.
        labels_file: Optional ``.npy`` with one bool/int label per point, in file order.
        xyz: Coordinates (N, 3) if the reader already has them; else taken from x/y/z columns.
        rgb: Colour (N, 3) if the reader already has it; else taken from red/green/blue columns.
        meta: Extra facts for ``meta``.
        rgb_peak: The colour maximum :func:`scale_rgb` decides by (default: this rgb's).
        whole: False for a chunk of a file (:mod:`pointcrack3d.io.chunks`): no labels file,
            and a chunk without a finite point is no error.
    """
    columns = dict(columns)
    source_names: dict[str, str] = {}
    if xyz is None:
        keys = [_find(columns, names) for names in (X_NAMES, Y_NAMES, Z_NAMES)]
        if None in keys:
            raise BadInputError(
                path, f"no x, y and z coordinates; the file has fields {sorted(columns)}"
            )
        xyz = np.column_stack([columns.pop(k).astype(np.float64) for k in keys])  # type: ignore[arg-type]
    if rgb is None:
        keys = [_find(columns, names) for names in (RED_NAMES, GREEN_NAMES, BLUE_NAMES)]
        if None not in keys:
            rgb = np.column_stack([columns.pop(k) for k in keys])  # type: ignore[arg-type]
            rgb = scale_rgb(rgb, rgb_peak)
    else:
        rgb = scale_rgb(rgb, rgb_peak)
    attrs: dict[str, np.ndarray | None] = {"intensity": None, "labels": None, "instance": None}
    for attr, choice, defaults in (
        ("intensity", intensity_field, INTENSITY_NAMES),
        ("labels", label_field, LABEL_NAMES),
        ("instance", instance_field, INSTANCE_NAMES),
    ):
        if attr == "labels" and labels_file is not None:
            continue  # the labels file wins; a label column in the file stays a field
        key = _choose(path, columns, choice, defaults, attr)
        if key is None:
            continue
        values = columns.pop(key)
        if values.ndim != 1:
            raise BadInputError(path, f"{attr} field '{key}' must have one value per point")
        if attr == "intensity":
            attrs[attr] = values.astype(np.float32)
        else:
            attrs[attr] = to_int32(path, values, key)
        if key != {"labels": "label"}.get(attr, attr):
            source_names[attr] = key
    for name in list(columns):
        if name in STANDARD_ATTRIBUTES:  # a raw field that would shadow an attribute
            columns[f"{name}_raw"] = columns.pop(name)
    info = dict(meta or {})
    if source_names:
        info["source_names"] = source_names
    cloud = PointCloud(xyz=xyz, rgb=rgb, fields=columns, meta=info, **attrs)
    if not whole:
        cloud.meta.update({"path": str(path), "format": fmt})
        return cloud
    return finish(path, fmt, cloud, labels_file)


def finish(
    path: Path, fmt: str, cloud: PointCloud, labels_file: str | os.PathLike[str] | None = None
) -> PointCloud:
    """Apply a labels file, count the points with NaN or infinite coordinates
    (``meta["nonfinite"]``) and refuse a cloud with no finite point."""
    cloud.meta.update({"path": str(path), "format": fmt})
    if labels_file is not None:
        cloud.labels = read_labels_file(labels_file, len(cloud))
    n_bad = int(len(cloud) - np.count_nonzero(np.isfinite(cloud.xyz).all(axis=1)))
    cloud.meta["nonfinite"] = n_bad
    if n_bad == len(cloud):
        extra = f" ({n_bad} had NaN or infinite coordinates)" if n_bad else ""
        raise BadInputError(path, "the cloud has no points" + extra)
    return cloud


def refuse_nonfinite_las(path, n_bad: int) -> None:
    """Refuse to write ``n_bad`` (> 0) points with NaN or infinite coordinates to LAS / LAZ,
    whose coordinates are scaled integers."""
    if n_bad:
        raise BadInputError(
            path,
            f"{n_bad} points have NaN or infinite coordinates, which LAS cannot store; "
            "write PLY, PCD, XYZ or NPZ",
        )


def drop_nonfinite(cloud: PointCloud, stacklevel: int = 3) -> PointCloud:
    """The cloud without its points with NaN or infinite coordinates, counted in
    ``meta["dropped_nonfinite"]`` and reported with a RuntimeWarning (:func:`finish` has
    counted them in ``meta["nonfinite"]``)."""
    if cloud.meta.get("nonfinite") == 0:  # the common case: nothing to look for again
        cloud.meta["dropped_nonfinite"] = 0
        return cloud
    finite = np.isfinite(cloud.xyz).all(axis=1)
    n_bad = int(len(cloud) - np.count_nonzero(finite))
    if not n_bad:
        cloud.meta["dropped_nonfinite"] = 0
        return cloud
    cloud = cloud.subset(finite)
    cloud.meta.update({"dropped_nonfinite": n_bad, "nonfinite": 0})
    warnings.warn(
        f"{cloud.meta.get('path')}: dropped {n_bad} points with NaN or infinite coordinates",
        RuntimeWarning,
        stacklevel=stacklevel + 1,
    )
    return cloud


def read_labels_file(labels_file: str | os.PathLike[str], n: int) -> np.ndarray:
    """Per-point labels (N,) int32 from a ``.npy`` bool or integer array aligned with the points."""
    p = check_input_path(labels_file)
    try:
        values = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise BadInputError(p, f"not a readable .npy labels file ({exc})") from None
    if values.ndim != 1 or values.shape[0] != n:
        raise BadInputError(
            p, f"labels file has shape {values.shape}, expected ({n},) to match the points"
        )
    if values.dtype.kind not in "biuf":
        raise BadInputError(p, f"labels file has dtype {values.dtype}, expected bool or int")
    return to_int32(p, values, "labels file")


def output_columns(cloud: PointCloud, *, source_names: bool = True) -> dict[str, np.ndarray]:
    """Every per-point attribute except xyz/rgb as 1-D columns named for the file.

    Standard attributes are named ``intensity``, ``label``, ``instance`` unless the cloud came
    from a file that used another default name (``meta["source_names"]``, e.g.
    ``scalar_Classification``), which is then reused.
    2-D extra fields (N, k) become ``name_0 .. name_{k-1}``.
    """
    names = dict(cloud.meta.get("source_names", {})) if source_names else {}
    defaults = {"intensity": INTENSITY_NAMES, "labels": LABEL_NAMES, "instance": INSTANCE_NAMES}
    # a source name is reused only when reading it back finds the same attribute
    names = {k: v for k, v in names.items() if k in defaults and v.lower() in defaults[k]}
    out: dict[str, np.ndarray] = {}
    for attr, default in (
        ("intensity", "intensity"),
        ("labels", "label"),
        ("instance", "instance"),
    ):
        value = getattr(cloud, attr)
        if value is not None:
            out[names.get(attr, default)] = value
    for name, value in cloud.fields.items():
        flat = value.reshape(len(value), -1)
        parts = (
            {name: value}
            if value.ndim == 1
            else {f"{name}_{j}": flat[:, j] for j in range(flat.shape[1])}
        )
        for key, column in parts.items():
            if key in out:
                raise BadInputError(None, f"field '{key}' clashes with another attribute's name")
            out[key] = column
    return out


def little_endian_body(columns: Sequence[tuple[str, np.ndarray]]) -> np.ndarray:
    """One little-endian structured array holding the (name, values) columns, for writing."""
    dtype = np.dtype([(name, "<" + values.dtype.str[1:]) for name, values in columns])
    body = np.empty(len(columns[0][1]) if columns else 0, dtype=dtype)
    for name, values in columns:
        body[name] = values
    return body
