"""PLY reader and writer: binary little/big endian and ASCII, float or double coordinates.

Only the ``vertex`` element is read; other elements (faces, ...) after it are ignored, and
elements before it are skipped when they have no list properties. Every vertex property is
kept: the standard ones map to PointCloud attributes (see :mod:`pointcrack3d.io`), the rest go
to ``fields`` under their own names (CloudCompare's ``scalar_`` prefix kept). The writer emits
binary little-endian PLY with double coordinates and each field in its own dtype.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.io._common import assemble, check_count, little_endian_body, output_columns
from pointcrack3d.io._text import parse_table

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
          "f4": "float", "f8": "double"}  # fmt: skip
_MAX_HEADER = 1 << 20


def _read_header(path: Path, f) -> tuple[str, list, int, int]:
    """Return (format, elements, header bytes, header lines) from an open binary file."""
    head = f.read(_MAX_HEADER)
    if not head.startswith(b"ply"):
        raise BadInputError(path, "not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise BadInputError(path, "PLY header has no 'end_header' line")
    stop = head.find(b"\n", end)
    if stop < 0:
        raise BadInputError(path, "PLY header ends without a newline")
    text = head[: stop + 1].decode("ascii", "replace")
    fmt, elements = None, []
    for k, raw in enumerate(text.splitlines()[1:-1], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) >= 3:
            if words[1] == "list" and len(words) == 5:
                elements[-1][2].append((words[4], None))
            elif words[1] in _TYPES and len(words) == 3:
                elements[-1][2].append((words[2], _TYPES[words[1]]))
            else:
                raise BadInputError(path, f"header line {k}: bad property '{raw.strip()}'")
        else:
            raise BadInputError(path, f"header line {k}: cannot read '{raw.strip()[:60]}'")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise BadInputError(path, f"unknown PLY format '{fmt}'")
    return fmt, elements, stop + 1, text.count("\n")


def ply_vertices(path: Path, f) -> tuple:
    """The vertex element of an open PLY file: (format, properties, count, header size, header
    lines, elements, vertex index) with the vertex element checked."""
    fmt, elements, header_bytes, header_lines = _read_header(path, f)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise BadInputError(path, "PLY file has no 'vertex' element")
    index = names.index("vertex")
    _, count, props = elements[index]
    if any(t is None for _, t in props):
        raise BadInputError(path, "list properties on the vertex element are not supported")
    if len({p for p, _ in props}) != len(props):
        raise BadInputError(path, "the vertex element repeats a property name")
    return fmt, props, count, header_bytes, header_lines, elements, index


def binary_body(path: Path, size: int, vertices: tuple) -> tuple[int, np.dtype]:
    """Where the vertex body of a binary PLY file starts and its record dtype (the size of
    the file checked)."""
    fmt, props, count, header_bytes, _, elements, index = vertices
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = header_bytes
    for name, n_before, before in elements[:index]:
        if any(t is None for _, t in before):
            raise BadInputError(path, f"cannot skip element '{name}' with list properties")
        offset += n_before * np.dtype([(p, order + t) for p, t in before]).itemsize
    dtype = np.dtype([(p, order + t) for p, t in props])
    check_count(path, count, size - offset, dtype.itemsize, "'element vertex'")
    _warn_trailing(path, size, offset + count * dtype.itemsize, elements[index + 1 :], order)
    return offset, dtype


def body_columns(body: np.ndarray) -> dict[str, np.ndarray]:
    """The columns of (a slice of) a binary vertex body, in native byte order."""
    return {
        p: body[p].astype(body[p].dtype.newbyteorder("="), copy=False) for p in body.dtype.names
    }


def read_ply(path: str | os.PathLike[str], **mapping) -> PointCloud:
    """Read the vertices of a PLY file (binary or ASCII) into a PointCloud.

    Args:
        path: The ``.ply`` file.
        **mapping: Field choices passed on to :func:`pointcrack3d.io._common.assemble`.

    Raises:
        BadInputError: Bad header, truncated body, missing x/y/z, no points.
    """
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        vertices = ply_vertices(path, f)
        fmt, _, count, header_bytes, header_lines, elements, index = vertices
        if fmt == "ascii":
            columns, extra = _read_ascii(path, f, elements, index, header_bytes, header_lines)
        else:
            offset, dtype = binary_body(path, size, vertices)
            f.seek(offset)
            body = np.fromfile(f, dtype=dtype, count=count)
            if body.shape[0] != count:  # pragma: no cover - size checked above
                raise BadInputError(path, "truncated PLY body")
            columns, extra = body_columns(body), {}
    return assemble(path, "ply", columns, meta={"ply_format": fmt, **extra}, **mapping)


def _warn_trailing(path: Path, size: int, end: int, after: list, order: str) -> None:
    """Warn when a binary file holds bytes past its last element (where the elements after
    the vertices have a fixed size, so that the end is known)."""
    if any(t is None for _, _, props in after for _, t in props):
        return
    end += sum(n * np.dtype([(p, order + t) for p, t in props]).itemsize for _, n, props in after)
    if size > end:
        warnings.warn(
            f"{path}: {size - end} bytes after the PLY data were ignored",
            RuntimeWarning,
            stacklevel=4,
        )


def _read_ascii(path, f, elements, index, header_bytes, header_lines):
    f.seek(0)
    buf = f.read()
    start, line = header_bytes, header_lines + 1
    for name, n_before, before in elements[:index]:
        ncols = len(before)
        if any(t is None for _, t in before):
            raise BadInputError(path, f"cannot skip ASCII element '{name}' with list properties")
        _, start = parse_table(path, buf, start, ncols, max_rows=n_before, first_line=line)
        line += n_before  # approximate when blank lines are present
    _, count, props = elements[index]
    check_count(path, count, len(buf) - start, 2 * len(props), "'element vertex'")
    table, _ = parse_table(path, buf, start, len(props), max_rows=count, first_line=line)
    if table.shape[0] != count:
        raise BadInputError(
            path, f"truncated: header says {count} vertices but only {table.shape[0]} rows follow"
        )
    columns = {}
    for j, (p, t) in enumerate(props):
        col = table[:, j]
        if t[0] in "iu":
            info = np.iinfo(t)
            if col.size and (col.min() < info.min or col.max() > info.max):
                raise BadInputError(path, f"property '{p}' has values outside {_NAMES[t]}")
        columns[p] = col.astype(t)
    return columns, {}


def ply_columns(cloud: PointCloud, path: Path) -> list[tuple[str, np.ndarray]]:
    """The (property name, values) columns :func:`write_ply` writes for ``cloud``."""
    cols: list[tuple[str, np.ndarray]] = [
        ("x", cloud.xyz[:, 0]), ("y", cloud.xyz[:, 1]), ("z", cloud.xyz[:, 2]),
    ]  # fmt: skip
    if cloud.rgb is not None:
        cols += [("red", cloud.rgb[:, 0]), ("green", cloud.rgb[:, 1]), ("blue", cloud.rgb[:, 2])]
    for name, value in output_columns(cloud).items():
        if value.dtype == np.bool_:
            value = value.astype(np.uint8)
        if value.dtype.str[1:] not in _NAMES:
            raise BadInputError(
                path, f"field '{name}' has dtype {value.dtype}, which PLY cannot store"
            )
        if not name or any(c.isspace() for c in name):
            raise BadInputError(path, f"field name '{name}' cannot be a PLY property name")
        cols.append((name, value))
    return cols


def ply_header(cols: list[tuple[str, np.ndarray]], count: int) -> bytes:
    """The header of a binary little-endian PLY file of ``count`` vertices with ``cols``."""
    lines = ["ply", "format binary_little_endian 1.0", "comment written by pointcrack3d",
             f"element vertex {count}"]  # fmt: skip
    lines += [f"property {_NAMES[v.dtype.str[1:]]} {name}" for name, v in cols]
    lines.append("end_header\n")
    return "\n".join(lines).encode("ascii")


def write_ply(cloud: PointCloud, path: str | os.PathLike[str]) -> Path:
    """Write ``cloud`` as binary little-endian PLY to exactly ``path`` (no atomic rename here).

    Coordinates are doubles; rgb as uchar red/green/blue; every other attribute and field in
    its own dtype (int64/uint64 are refused: PLY has no 64-bit integers).
    """
    path = Path(path)
    cols = ply_columns(cloud, path)
    with open(path, "wb") as f:
        f.write(ply_header(cols, len(cloud)))
        little_endian_body(cols).tofile(f)
    return path
