"""Atomic output files: write to a temporary file beside the target, then rename."""

from __future__ import annotations

import contextlib
import csv
import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from pointcrack3d.errors import BadInputError, OutputExistsError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    If the body raises (or the process dies), the target is untouched and the temporary file
    is removed, so a partial file never appears under the final name.

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is False.
        BadInputError: The folder or the file cannot be written (an OSError while writing,
            e.g. a full disk).
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(path)
    if path.is_dir():
        raise BadInputError(path, "is a directory, expected an output file name")
    folder = path.parent if str(path.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.name}.", suffix=f".part{path.suffix}", dir=folder
        )
    except OSError as exc:
        raise BadInputError(folder, f"cannot write outputs here: {exc.strerror or exc}") from None
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # As an ordinary new file would be, not mkstemp's 0600; set after writing, since some
        # writers (safetensors) create the file anew.
        os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    except OSError as exc:  # a full disk, a quota, a folder gone: one line, no partial file
        if isinstance(exc, FileExistsError):  # OutputExistsError among them
            raise
        raise BadInputError(path, f"cannot write: {exc.strerror or exc}") from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_csv(
    path: str | os.PathLike[str],
    header: Sequence[str],
    rows: Iterable[Sequence[object]],
    *,
    overwrite: bool = False,
) -> Path:
    """Write a header and rows of cells as one CSV file, through :func:`atomic_path`."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        with open(tmp, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(header)
            writer.writerows(rows)
    return Path(path)
