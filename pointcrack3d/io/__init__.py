"""Point-cloud files in and out: :func:`read_cloud` and :func:`write_cloud`, dispatched on suffix.

Formats (suffix, lower-case): ``.ply`` (binary little/big endian and ASCII), ``.las`` / ``.laz``
(LAS 1.2-1.4, LAZ through lazrs), ``.e57`` (read only; needs the ``e57`` extra), ``.pcd``
(ASCII and binary), ``.xyz`` / ``.txt`` / ``.csv`` (numeric columns) and ``.npz`` (lossless
native format).

Attribute names (case-insensitive, first match wins; pass a field name to choose, or "none"):

- intensity <- intensity, scalar_intensity, i, reflectance, scalar_scalar_field, scalar_field
- labels    <- label, labels, scalar_label, scalar_labels, class, classification,
  scalar_classification (LAS classification is the labels; 0 surface, 1 crack)
- instance  <- instance, scalar_instance, instance_id, crack_id_true
- rgb       <- red/green/blue, r/g/b, colorRed/... ; uint8 kept; integer colour whose maximum
  is above 255 is 16-bit and divided by 257; float colour with maximum <= 1 is multiplied by 255
- labels may instead come from ``labels_file``: a ``.npy`` bool/int array, one per point.

Every other column is kept in ``cloud.fields`` under the file's own name (a ``scalar_`` prefix
is kept, so a round trip gives back the same names). The name a standard attribute had in the
file is remembered in ``meta["source_names"]`` and reused when writing if it is one of the
default names above (so it reads back as the same attribute).

Points with NaN or infinite coordinates are counted in ``meta["nonfinite"]``. By default they
are dropped, counted in ``meta["dropped_nonfinite"]`` and reported with a RuntimeWarning;
``nonfinite="keep"`` keeps every point in file order (``detect`` does, so its output has a row
for every input point). A cloud with no finite point is a :class:`BadInputError`. PLY, PCD,
XYZ and NPZ store such points as they are; LAS cannot (its coordinates are scaled integers),
and writing them there is refused. Writers write to a temporary file beside the target and
rename it (see :mod:`.atomic`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud, validate_cloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.io._common import check_input_path, drop_nonfinite, refuse_nonfinite_las
from pointcrack3d.io.atomic import atomic_path

#: Suffix -> format name.
SUFFIXES = {
    ".ply": "ply", ".las": "las", ".laz": "laz", ".e57": "e57", ".pcd": "pcd",
    ".xyz": "xyz", ".txt": "xyz", ".csv": "xyz", ".pts": "xyz", ".npz": "npz",
}  # fmt: skip
READ_FORMATS = ("ply", "las", "laz", "e57", "pcd", "xyz", "npz")
WRITE_FORMATS = ("ply", "las", "laz", "pcd", "xyz", "npz")


def format_of(path: str | os.PathLike[str], format: str | None = None) -> str:
    """The format name for ``path`` (from its suffix) or the explicit ``format``."""
    if format is not None:
        fmt = format.lower().lstrip(".")
        fmt = SUFFIXES.get("." + fmt, fmt)
        if fmt not in READ_FORMATS:
            raise BadInputError(path, f"unknown format '{format}'; known: {list(READ_FORMATS)}")
        return fmt
    suffix = Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise BadInputError(
            path, f"unknown file type '{suffix}'; known suffixes: {', '.join(SUFFIXES)}"
        )
    return SUFFIXES[suffix]


def read_cloud(
    path: str | os.PathLike[str],
    *,
    intensity_field: str | None = None,
    label_field: str | None = None,
    instance_field: str | None = None,
    labels_file: str | Path | None = None,
    columns: Sequence[str] | None = None,
    nonfinite: str = "drop",
) -> PointCloud:
    """Read a point-cloud file into a PointCloud, choosing the reader by suffix.

    Args:
        path: The file.
        intensity_field, label_field, instance_field: File field to use for that attribute
            (case-insensitive; "none" for none); None uses the default names above.
        labels_file: ``.npy`` bool/int labels aligned with the file's point order.
        columns: Column names of an XYZ/TXT/CSV file (overrides its header line).
        nonfinite: "drop" (warned) or "keep" the points with NaN or infinite coordinates.

    Returns:
        The cloud with ``meta["path"]``, ``meta["format"]``, ``meta["nonfinite"]`` (such
        points now in the cloud) and, when dropped, ``meta["dropped_nonfinite"]``.

    Raises:
        BadInputError: Missing path, unknown suffix, unreadable or empty file.
        MissingDependencyError: ``.e57`` without pye57.
    """
    if nonfinite not in ("drop", "keep"):
        raise BadInputError(path, f"nonfinite must be 'drop' or 'keep', got {nonfinite!r}")
    fmt = format_of(path)
    path = check_input_path(path)
    mapping = dict(
        intensity_field=intensity_field,
        label_field=label_field,
        instance_field=instance_field,
        labels_file=labels_file,
    )
    if fmt == "ply":
        from pointcrack3d.io.ply import read_ply as reader
    elif fmt in ("las", "laz"):
        from pointcrack3d.io.las import read_las as reader
    elif fmt == "e57":
        from pointcrack3d.io.e57 import read_e57 as reader
    elif fmt == "pcd":
        from pointcrack3d.io.pcd import read_pcd as reader
    elif fmt == "npz":
        from pointcrack3d.io.npz import read_npz as reader
    else:
        from pointcrack3d.io.xyz import read_xyz

        cloud = read_xyz(path, columns=columns, **mapping)
        return drop_nonfinite(cloud) if nonfinite == "drop" else cloud
    if columns is not None:
        raise BadInputError(path, "columns= applies only to XYZ/TXT/CSV files")
    cloud = reader(path, **mapping)
    return drop_nonfinite(cloud) if nonfinite == "drop" else cloud


def write_cloud(
    cloud: PointCloud,
    path: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    format: str | None = None,
) -> Path:
    """Write ``cloud`` to ``path`` atomically; the format comes from ``format`` or the suffix.

    Every attribute and extra field is stored (LAS: extra-bytes dimensions), so reading the
    file back gives the same points in the same order.

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is False.
        BadInputError: Unknown or read-only format, a field the format cannot store, or
            NaN / infinite coordinates in a LAS / LAZ file.
    """
    path = Path(path)
    fmt = format_of(path, format)
    if fmt not in WRITE_FORMATS:
        raise BadInputError(path, f"cannot write {fmt} files; writable: {list(WRITE_FORMATS)}")
    validate_cloud(cloud, str(path), allow_nonfinite=True)
    if fmt in ("las", "laz"):
        refuse_nonfinite_las(path, int((~np.isfinite(cloud.xyz).all(axis=1)).sum()))
    if fmt == "ply":
        from pointcrack3d.io.ply import write_ply as writer
    elif fmt in ("las", "laz"):
        from pointcrack3d.io.las import write_las

        def writer(c, p):
            return write_las(c, p, compressed=fmt == "laz")
    elif fmt == "pcd":
        from pointcrack3d.io.pcd import write_pcd as writer
    elif fmt == "npz":
        from pointcrack3d.io.npz import write_npz as writer
    else:
        from pointcrack3d.io.xyz import write_xyz

        def writer(c, p):
            return write_xyz(c, p, delimiter="," if path.suffix.lower() == ".csv" else " ")

    with atomic_path(path, overwrite=overwrite) as tmp:
        writer(cloud, tmp)
    return path


__all__ = ["atomic_path", "format_of", "read_cloud", "write_cloud"]
