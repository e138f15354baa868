"""PCD (Point Cloud Library) reader and writer: ``DATA ascii`` and ``DATA binary``.

``binary_compressed`` (LZF) is refused with a :class:`BadInputError`. A packed ``rgb`` /
``rgba`` field (float32 or uint32 holding ``r << 16 | g << 8 | b``) becomes ``cloud.rgb``;
fields with ``COUNT k > 1`` become (N, k) fields. The writer emits ``DATA binary`` with double
x/y/z, a packed float32 ``rgb`` (PCL's convention) and every other attribute in its own dtype.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.io._common import assemble, check_count, little_endian_body, output_columns
from pointcrack3d.io._text import parse_table

_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS")


def _parse_header(path: Path, buf: bytes) -> tuple[dict, int, int]:
    header: dict[str, list[str]] = {}
    pos, line = 0, 0
    while True:
        end = buf.find(b"\n", pos, pos + 65536)
        if end < 0:
            raise BadInputError(path, "PCD header has no DATA line")
        line += 1
        words = buf[pos:end].decode("ascii", "replace").split()
        pos = end + 1
        if not words or words[0].startswith("#"):
            continue
        key = words[0].upper()
        if key == "DATA":
            header["DATA"] = words[1:]
            return header, pos, line + 1
        if key not in _KEYS:
            raise BadInputError(path, f"header line {line}: unknown PCD key '{words[0][:40]}'")
        header[key] = words[1:]


def _unpack_rgb(packed: np.ndarray) -> np.ndarray:
    u = np.ascontiguousarray(packed).view(np.uint32)
    return np.column_stack([(u >> 16) & 255, (u >> 8) & 255, u & 255]).astype(np.uint8)


def read_pcd(path: str | os.PathLike[str], **mapping) -> PointCloud:
    """Read an ASCII or binary PCD file into a PointCloud.

    Args:
        path: The ``.pcd`` file.
        **mapping: Field choices passed on to :func:`pointcrack3d.io._common.assemble`.

    Raises:
        BadInputError: Bad header, compressed data, truncated body, missing x/y/z, no points.
    """
    path = Path(path)
    buf = path.read_bytes()
    header, start, line = _parse_header(path, buf)
    names = header.get("FIELDS", [])
    n_f = len(names)
    sizes = header.get("SIZE", [])
    types = header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * n_f)
    if not names or not (len(sizes) == len(types) == len(counts) == n_f):
        raise BadInputError(path, "PCD header FIELDS, SIZE, TYPE and COUNT do not match")
    try:
        counts_i = [int(c) for c in counts]
        if "POINTS" in header:
            n_points = int(header["POINTS"][0])
        else:
            n_points = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (KeyError, ValueError, IndexError):
        raise BadInputError(path, "PCD header has no valid POINTS or WIDTH/HEIGHT") from None
    dtypes = []
    for name, size, kind in zip(names, sizes, types, strict=True):
        code = {"F": "f", "I": "i", "U": "u"}.get(kind.upper())
        if code is None or size not in ("1", "2", "4", "8") or (code == "f" and size in "12"):
            raise BadInputError(path, f"field '{name}' has unsupported TYPE {kind} SIZE {size}")
        dtypes.append("<" + code + size)
    mode = (header["DATA"] or [""])[0].lower()
    if mode == "binary":
        dtype = np.dtype([(n, t, (c,)) if c > 1 else (n, t)
                          for n, t, c in zip(names, dtypes, counts_i, strict=True)])  # fmt: skip
        check_count(path, n_points, len(buf) - start, dtype.itemsize, "POINTS")
        body = np.frombuffer(buf, dtype=dtype, count=n_points, offset=start)
        columns = {n: np.array(body[n]) for n in names}
    elif mode == "ascii":
        width = sum(counts_i)
        check_count(path, n_points, len(buf) - start, 2 * width, "POINTS")
        table, _ = parse_table(path, buf, start, width, max_rows=n_points, first_line=line)
        if table.shape[0] != n_points:
            raise BadInputError(
                path, f"truncated: header says {n_points} points but {table.shape[0]} rows follow"
            )
        columns, j = {}, 0
        for n, t, c in zip(names, dtypes, counts_i, strict=True):
            block = table[:, j : j + c]
            if n.lower() in ("rgb", "rgba") and t[1] == "f" and c == 1:
                columns[n] = block[:, 0].astype(np.float32)  # packed colour: keep the bits
            else:
                columns[n] = (block[:, 0] if c == 1 else block).astype(t)
            j += c
    elif mode == "binary_compressed":
        raise BadInputError(path, "PCD 'binary_compressed' is not supported; save as binary")
    else:
        raise BadInputError(path, f"unknown PCD DATA mode '{mode}'")
    rgb = None
    for key in list(columns):
        if key.lower() in ("rgb", "rgba") and columns[key].ndim == 1 and columns[key].itemsize == 4:
            rgb = _unpack_rgb(columns.pop(key))
            break
    return assemble(path, "pcd", columns, rgb=rgb, meta={"pcd_data": mode}, **mapping)


def write_pcd(cloud: PointCloud, path: str | os.PathLike[str]) -> Path:
    """Write ``cloud`` as binary PCD (v0.7) to exactly ``path``."""
    path = Path(path)
    cols: list[tuple[str, np.ndarray]] = [("x", cloud.xyz[:, 0]), ("y", cloud.xyz[:, 1]),
                                          ("z", cloud.xyz[:, 2])]  # fmt: skip
    if cloud.rgb is not None:
        rgb = cloud.rgb.astype(np.uint32)
        packed = ((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]).view(np.float32)
        cols.append(("rgb", packed))
    for name, value in output_columns(cloud).items():
        if value.dtype == np.bool_:
            value = value.astype(np.uint8)
        if value.dtype.kind not in "iuf" or not name or any(c.isspace() for c in name):
            raise BadInputError(path, f"field '{name}' ({value.dtype}) cannot be stored in PCD")
        cols.append((name, value))
    body = little_endian_body(cols)
    kinds = {"f": "F", "i": "I", "u": "U"}
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format (written by pointcrack3d)",
        "VERSION 0.7",
        "FIELDS " + " ".join(n for n, _ in cols),
        "SIZE " + " ".join(str(v.dtype.itemsize) for _, v in cols),
        "TYPE " + " ".join(kinds[v.dtype.kind] for _, v in cols),
        "COUNT " + " ".join("1" for _ in cols),
        f"WIDTH {len(cloud)}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {len(cloud)}",
        "DATA binary\n",
    ]
    with open(path, "wb") as f:
        f.write("\n".join(lines).encode("ascii"))
        body.tofile(f)
    return path
