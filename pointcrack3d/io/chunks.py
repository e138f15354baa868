"""Point-cloud files a chunk of points at a time: read in file order, written as they come.

Detection by blocks (:mod:`pointcrack3d.stream`) reads a scan more than once in chunks and
writes its labelled copy chunk by chunk, so its memory does not grow with the scan. LAS / LAZ
(laspy's chunked reader and writer) and binary PLY are read in chunks; the
other formats are read whole and handed out in chunks. PLY and LAS / LAZ are written in
chunks; the other formats are gathered and written whole at the end. Each chunk is the
:class:`~pointcrack3d.cloud.PointCloud` :func:`~pointcrack3d.io.read_cloud` would give for
those points (``nonfinite="keep"``): the same attributes, fields and colour scaling.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pointcrack3d.cloud import PointCloud, concatenate
from pointcrack3d.errors import BadInputError
from pointcrack3d.io._common import (
    assemble,
    check_input_path,
    read_labels_file,
    refuse_nonfinite_las,
)

#: Points per chunk unless told.
CHUNK_POINTS = 1_000_000


def point_count(path: str | os.PathLike[str]) -> int | None:
    """The number of points a PLY or LAS / LAZ file's header declares, without reading its
    points; None for another format or a header that cannot be read (reading says why)."""
    suffix = Path(path).suffix.lower()
    try:
        if suffix == ".ply":
            from pointcrack3d.io.ply import ply_vertices

            with open(path, "rb") as f:
                return int(ply_vertices(Path(path), f)[2])
        if suffix in (".las", ".laz"):
            import laspy

            with laspy.open(path, read_evlrs=False) as reader:
                return int(reader.header.point_count)
    except Exception:  # noqa: BLE001 - any unreadable header: reading it says why
        return None
    return None


class ChunkReader:
    """The points of one scan file in chunks of ``chunk_points``, in file order.

    :meth:`survey` is a first pass over the raw chunks (what the file's colour scaling and
    LAS dimensions depend on) that yields each chunk's coordinates; iterating the reader
    after it gives the chunks as clouds. ``n`` is the number of points in the file.

    Args:
        path: The scan.
        chunk_points: Points per chunk.
        **mapping: Field choices, as :func:`~pointcrack3d.io.read_cloud` takes them.
    """

    def __init__(self, path: str | os.PathLike[str], chunk_points: int = CHUNK_POINTS,
                 **mapping) -> None:  # fmt: skip
        from pointcrack3d.io import format_of

        self.format = format_of(path)
        self.path = check_input_path(path)
        self.chunk_points = max(1, int(chunk_points))
        self.labels_file = mapping.pop("labels_file", None)
        self.columns = mapping.pop("columns", None)
        self.mapping = mapping
        self._whole: PointCloud | None = None
        self._labels: np.ndarray | None = None
        self._rgb_peak: float | None = None
        self._nonzero: set[str] = set()
        self.kind = "whole"
        if self.format == "ply":
            self._open_ply()
        elif self.format in ("las", "laz"):
            from pointcrack3d.io.las import open_las

            reader, self.n = open_las(self.path)
            reader.close()
            self.kind = "las"
        if self.kind == "whole":
            from pointcrack3d.io import read_cloud

            self._whole = read_cloud(self.path, nonfinite="keep", columns=self.columns,
                                     labels_file=self.labels_file, **mapping)  # fmt: skip
            self.n = len(self._whole)
        elif self.labels_file is not None:
            self._labels = read_labels_file(self.labels_file, self.n)

    @property
    def streamed(self) -> bool:
        """Whether the file is read a chunk at a time (else it is held whole)."""
        return self.kind != "whole"

    def _open_ply(self) -> None:
        from pointcrack3d.io.ply import binary_body, ply_vertices

        with open(self.path, "rb") as f:
            vertices = ply_vertices(self.path, f)
        if vertices[0] == "ascii":
            return
        offset, dtype = binary_body(self.path, self.path.stat().st_size, vertices)
        self.n = int(vertices[2])
        self._ply = (offset, dtype, vertices[0])
        self.kind = "ply"

    def _ply_chunks(self) -> Iterator[np.ndarray]:
        """The vertex records, a chunk at a time (read, not memory-mapped: mapped pages
        would count as the process's memory)."""
        offset, dtype, _ = self._ply
        with open(self.path, "rb") as f:
            for lo in range(0, self.n, self.chunk_points):
                f.seek(offset + lo * dtype.itemsize)
                count = min(self.chunk_points, self.n - lo)
                body = np.fromfile(f, dtype=dtype, count=count)
                if body.shape[0] != count:  # pragma: no cover - the size was checked
                    raise BadInputError(self.path, "truncated PLY body")
                yield body

    def _raw(self) -> Iterator[tuple]:
        """(xyz, raw rgb or None, columns) per chunk, in file order."""
        if self.kind == "ply":
            from pointcrack3d.io._common import BLUE_NAMES, GREEN_NAMES, RED_NAMES, _find
            from pointcrack3d.io.ply import body_columns

            for body in self._ply_chunks():
                columns = body_columns(body)
                keys = [_find(columns, names) for names in (RED_NAMES, GREEN_NAMES, BLUE_NAMES)]
                rgb = None if None in keys else np.column_stack([columns[k] for k in keys])
                yield None, rgb, columns
        else:
            from pointcrack3d.io.las import LasLayout, las_chunks, open_las

            reader, count = open_las(self.path)
            with reader:
                self._layout = LasLayout(reader.header)
                for chunk in las_chunks(self.path, reader, count, self.chunk_points):
                    yield self._layout.columns(chunk)

    def survey(self) -> Iterator[np.ndarray]:
        """A first pass: each chunk's (m, 3) coordinates; records the colour maximum and the
        LAS dimensions that hold a value, which the chunks then read with."""
        if not self.streamed:
            for lo in range(0, self.n, self.chunk_points):
                yield self._whole.xyz[lo : lo + self.chunk_points]
            return
        peak = None
        from pointcrack3d.io._common import X_NAMES, Y_NAMES, Z_NAMES, _find

        for xyz, rgb, columns in self._raw():
            if rgb is not None and rgb.size:
                top = float(np.nanmax(rgb)) if rgb.dtype.kind == "f" else float(rgb.max())
                peak = top if peak is None else max(peak, top)
            if xyz is None:
                keys = [_find(columns, names) for names in (X_NAMES, Y_NAMES, Z_NAMES)]
                if None in keys:
                    raise BadInputError(
                        self.path,
                        f"no x, y and z coordinates; the file has fields {sorted(columns)}",
                    )
                xyz = np.column_stack([columns[k].astype(np.float64) for k in keys])
            self._nonzero |= {d for d, v in columns.items() if v.any()}
            yield xyz
        self._rgb_peak = peak

    def __iter__(self) -> Iterator[PointCloud]:
        if not self.streamed:
            for lo in range(0, self.n, self.chunk_points):
                yield self._whole.subset(slice(lo, lo + self.chunk_points))
            return
        done = 0
        for xyz, rgb, columns in self._raw():
            if self.kind == "las":
                self._layout.keep(columns, self._nonzero)
                rgb = rgb if self._layout.rgb_kept() else None
                meta = dict(self._layout.meta)
                fmt = self._layout.format
                cloud = assemble(self.path, fmt, columns, xyz=xyz, rgb=rgb, meta=meta,
                                 rgb_peak=self._rgb_peak, whole=False, **self.mapping)  # fmt: skip
            else:
                meta = {"ply_format": self._ply[2]}
                cloud = assemble(self.path, "ply", columns, meta=meta, rgb_peak=self._rgb_peak,
                                 whole=False, **self.mapping)  # fmt: skip
            if self._labels is not None:
                cloud.labels = self._labels[done : done + len(cloud)]
            done += len(cloud)
            yield cloud


class ChunkWriter:
    """A labelled cloud written a chunk at a time to ``path`` (atomically: a temporary file
    beside it is renamed onto it by :meth:`close`; :meth:`abort` removes it).

    Args:
        path: The target; its suffix (or ``format``) names the format.
        count: Points the whole cloud has (PLY's header needs it first).
        summary: For LAS / LAZ, the :class:`~pointcrack3d.io.las.LasSummary` of the whole
            cloud (its header depends on the whole).
        overwrite: Replace an existing file.
    """

    def __init__(self, path: str | os.PathLike[str], count: int, summary=None, *,
                 overwrite: bool = False, format: str | None = None) -> None:  # fmt: skip
        from pointcrack3d.io import WRITE_FORMATS, format_of
        from pointcrack3d.io.atomic import atomic_path

        self.path = Path(path)
        self.format = format_of(self.path, format)
        if self.format not in WRITE_FORMATS:
            raise BadInputError(self.path, f"cannot write {self.format} files; writable: "
                                f"{list(WRITE_FORMATS)}")  # fmt: skip
        self.count, self.summary, self.written = int(count), summary, 0
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_path(self.path, overwrite=overwrite))
        self._file = self._las = self._plan = None
        self._parts: list[PointCloud] = []
        self._cols: list[str] | None = None

    def write(self, chunk: PointCloud) -> None:
        """Append the next chunk of points."""
        if self.format == "ply":
            self._write_ply(chunk)
        elif self.format in ("las", "laz"):
            self._write_las(chunk)
        else:
            self._parts.append(chunk)
        self.written += len(chunk)

    def _write_ply(self, chunk: PointCloud) -> None:
        from pointcrack3d.io._common import little_endian_body
        from pointcrack3d.io.ply import ply_columns, ply_header

        cols = ply_columns(chunk, self.path)
        if self._file is None:
            self._file = open(self._tmp, "wb")  # noqa: SIM115 - closed by close() / abort()
            self._file.write(ply_header(cols, self.count))
            self._cols = [(name, v.dtype) for name, v in cols]
        if [(name, v.dtype) for name, v in cols] != self._cols:
            raise BadInputError(self.path, "a chunk's fields differ from the first chunk's")
        little_endian_body(cols).tofile(self._file)

    def _write_las(self, chunk: PointCloud) -> None:
        import laspy

        from pointcrack3d.io.las import LasPlan, laz_backend

        refuse_nonfinite_las(self.path, int((~np.isfinite(chunk.xyz).all(axis=1)).sum()))
        if self._las is None:
            self._plan = LasPlan(chunk, self.path, self.summary)
            compressed = self.format == "laz"
            backend = laz_backend() if compressed else None
            self._las = laspy.open(self._tmp, mode="w", header=self._plan.header,
                                   do_compress=compressed, laz_backend=backend)  # fmt: skip
        self._las.write_points(self._plan.points(chunk))

    def close(self) -> Path:
        """Finish the file and give it its name."""
        from pointcrack3d.io import write_cloud

        if self.written != self.count:
            self.abort()
            raise BadInputError(self.path, f"{self.written} points written of {self.count}")
        if self._file is not None:
            self._file.close()
        if self._las is not None:
            self._las.close()
        if self.format not in ("ply", "las", "laz"):
            whole = concatenate(self._parts)
            write_cloud(whole, self._tmp, overwrite=True, format=self.format)
        elif self.written == 0:
            raise BadInputError(self.path, "no points to write")
        self._stack.close()
        return self.path

    def abort(self) -> None:
        """Remove what was written; the target is untouched."""
        for handle in (self._file, self._las):
            if handle is not None:
                with contextlib.suppress(Exception):
                    handle.close()
        self._file = self._las = None
        self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)
