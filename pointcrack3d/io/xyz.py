"""XYZ / TXT / CSV / PTS: one point per line, numeric columns, with a column mapping.

Separators: spaces, tabs, commas or semicolons. Column names come from ``columns=`` (API) or
``--columns`` (CLI) if given, else from a header line (a first line that is not numeric, or a
comment line starting with ``//`` or ``#`` just before the numbers, as CloudCompare writes),
else from the column count: 3 ``x y z``; 4 ``x y z intensity``; 6 ``x y z r g b``;
7 ``x y z r g b intensity``; otherwise ``x y z field_3 field_4 ...``. A PTS-style first line
holding only the point count is skipped. Values are parsed as float64, so extra fields read
back as float64 (integers up to 2**53 exactly). The writer puts a ``//`` header line first and
uses commas for ``.csv``, spaces otherwise; floats are written with enough digits to read
back the same float64 value.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.io._common import assemble, check_count, output_columns
from pointcrack3d.io._text import count_columns, parse_table

_DEFAULTS = {
    3: ["x", "y", "z"],
    4: ["x", "y", "z", "intensity"],
    6: ["x", "y", "z", "r", "g", "b"],
    7: ["x", "y", "z", "r", "g", "b", "intensity"],
}


def _is_numeric(tokens: list[str]) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return bool(tokens)


def _tokens(line: bytes) -> list[str]:
    text = line.decode("utf-8", "replace").strip()
    for sep in ",;\t":
        text = text.replace(sep, " ")
    return text.split()


def read_xyz(
    path: str | os.PathLike[str], *, columns: Sequence[str] | None = None, **mapping
) -> PointCloud:
    """Read a text point file into a PointCloud (see the module docstring for the rules).

    Args:
        path: The ``.xyz`` / ``.txt`` / ``.csv`` / ``.pts`` file.
        columns: Name of each column, overriding any header line.
        **mapping: Field choices passed on to :func:`pointcrack3d.io._common.assemble`.

    Raises:
        BadInputError: A row with the wrong number of values (its line number is given), a
            value that is not a number, no x/y/z column, or no points.
    """
    path = Path(path)
    buf = path.read_bytes()
    start, line_no, header = 0, 1, None
    # header and comment lines at the top
    while start < len(buf):
        end = buf.find(b"\n", start)
        end = len(buf) if end < 0 else end
        raw = buf[start:end].strip()
        is_comment = raw.startswith((b"#", b"//"))
        if raw and not is_comment and _is_numeric(_tokens(raw)):
            break
        if raw:
            names = _tokens(raw.lstrip(b"#/"))
            if names and not _is_numeric(names):
                header = names
        start, line_no = end + 1, line_no + 1
    # a PTS count line: one integer, followed by a longer row
    end = buf.find(b"\n", start)
    end = len(buf) if end < 0 else end
    first = _tokens(buf[start:end])
    if len(first) == 1 and first[0].isdigit() and end < len(buf):
        nxt = buf.find(b"\n", end + 1)
        if count_columns(buf[end + 1 : nxt if nxt >= 0 else len(buf)]) > 1:
            start, line_no = end + 1, line_no + 1
            end = nxt if nxt >= 0 else len(buf)
            first = _tokens(buf[start:end])
    ncols = len(first)
    if columns is not None:
        names = [str(c) for c in columns]
        if ncols and len(names) != ncols:
            raise BadInputError(
                path, f"columns= names {len(names)} columns but line {line_no} has {ncols}"
            )
    elif header is not None and (ncols == 0 or len(header) == ncols):
        names = header
    else:
        names = _DEFAULTS.get(ncols, ["x", "y", "z", *[f"field_{j}" for j in range(3, ncols)]])
    if ncols == 0:
        raise BadInputError(path, "the cloud has no points")
    if len(names) != ncols:
        raise BadInputError(
            path, f"line {line_no} has {ncols} value(s); a point needs at least x, y and z"
        )
    if len({n.lower() for n in names}) != len(names):
        raise BadInputError(path, f"column names repeat: {names}")
    check_count(path, 1, len(buf) - start, 2 * ncols - 1, "rows")
    table, _ = parse_table(path, buf, start, ncols, first_line=line_no)
    cols = {name: np.ascontiguousarray(table[:, j]) for j, name in enumerate(names)}
    del table
    return assemble(path, "xyz", cols, **mapping)


def write_xyz(cloud: PointCloud, path: str | os.PathLike[str], *, delimiter: str = " ") -> Path:
    """Write ``cloud`` as text to exactly ``path``: a ``//`` header line, then one row per point."""
    path = Path(path)
    cols: list[tuple[str, np.ndarray]] = [("x", cloud.xyz[:, 0]), ("y", cloud.xyz[:, 1]),
                                          ("z", cloud.xyz[:, 2])]  # fmt: skip
    if cloud.rgb is not None:
        cols += [("red", cloud.rgb[:, 0]), ("green", cloud.rgb[:, 1]), ("blue", cloud.rgb[:, 2])]
    cols += list(output_columns(cloud).items())
    formats = []
    for name, value in cols:
        if any(c.isspace() or c in ",;" for c in name) or not name:
            raise BadInputError(path, f"field name '{name}' cannot be a text column name")
        if value.dtype.kind in "iub":
            formats.append("%d")
        elif value.dtype.kind == "f":  # shortest repr of the float64 value: exact
            formats.append("%r")
        else:
            raise BadInputError(path, f"field '{name}' has dtype {value.dtype}, not numeric")
    fmt = delimiter.join(formats)
    step = 200_000
    with open(path, "w", encoding="ascii") as f:
        f.write("//" + delimiter.join(name for name, _ in cols) + "\n")
        for lo in range(0, len(cloud), step):
            rows = zip(*(v[lo : lo + step].tolist() for _, v in cols), strict=True)
            f.write("\n".join(fmt % row for row in rows))
            f.write("\n")
    return path
