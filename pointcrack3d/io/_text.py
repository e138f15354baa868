"""Fast parsing of whitespace/comma separated numeric tables (ASCII PLY/PCD bodies, XYZ/CSV).

A numba pass checks the column count of every row (so a short row is reported with its line
number) and finds where the table ends; numpy then parses all numbers of the validated block in
one call. Separators: space, tab, comma, semicolon; ``\\r`` is ignored; blank lines are skipped.
"""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np

from pointcrack3d.errors import BadInputError

_SEPARATORS = b" \t,;\r"
_TO_SPACE = bytes.maketrans(b"\t,;\r", b"    ")


@numba.njit(cache=True, nogil=True)
def _scan(buf: np.ndarray, start: int, ncols: int, max_rows: int) -> tuple[int, int, int, int]:
    """Return (rows, end offset, bad row line offset or -1, token count on the bad row)."""
    n = buf.shape[0]
    i = start
    rows = 0
    line = 0
    while i < n and (max_rows < 0 or rows < max_rows):
        tokens = 0
        in_token = False
        while i < n and buf[i] != 10:
            c = buf[i]
            sep = c == 32 or c == 9 or c == 44 or c == 59 or c == 13
            if sep:  # so "1,,3" has two values and is reported as short
                in_token = False
            elif not in_token:
                in_token = True
                tokens += 1
            i += 1
        if tokens > 0:
            if tokens != ncols:
                return rows, i, line, tokens
            rows += 1
        line += 1
        i += 1
    return rows, min(i, n), -1, 0


def count_columns(line: bytes) -> int:
    """Number of values on one text line."""
    return len(line.translate(_TO_SPACE).split())


def parse_table(
    path: Path,
    buf: bytes | np.ndarray,
    start: int,
    ncols: int,
    *,
    max_rows: int = -1,
    first_line: int = 1,
) -> tuple[np.ndarray, int]:
    """Parse rows of ``ncols`` numbers from ``buf[start:]`` into an (R, ncols) float64 array.

    Args:
        path: The file, for error messages.
        buf: The whole file's bytes.
        start: Byte offset where the table begins.
        ncols: Values expected on each row.
        max_rows: Stop after this many rows (-1: read to the end).
        first_line: 1-based line number of the line at ``start``, for error messages.

    Returns:
        The table and the byte offset just past its last row.
    """
    arr = np.frombuffer(buf, dtype=np.uint8)
    rows, end, bad, got = _scan(arr, start, ncols, max_rows)
    if bad >= 0:
        raise BadInputError(
            path,
            f"line {first_line + bad}: expected {ncols} values, found {got}",
        )
    if rows == 0:
        return np.empty((0, ncols)), end
    text = bytes(arr[start:end]).translate(_TO_SPACE)
    try:
        values = np.fromstring(text, sep=" ")  # noqa: NPY201 - text mode is not deprecated
    except ValueError:
        values = None
    if values is None or values.size != rows * ncols:
        raise BadInputError(path, _first_bad_number(text, first_line))
    return values.reshape(rows, ncols), end


def _first_bad_number(text: bytes, first_line: int) -> str:
    """Describe the first token that is not a number (slow; only on the error path)."""
    for k, line in enumerate(text.split(b"\n")):
        for token in line.split():
            try:
                float(token)
            except ValueError:
                shown = token[:40].decode("utf-8", "replace")
                return f"line {first_line + k}: '{shown}' is not a number"
    return "could not parse the numbers"  # pragma: no cover - fromstring and float agree
