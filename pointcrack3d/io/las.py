"""LAS / LAZ 1.2-1.4 reader and writer (laspy, LAZ through lazrs).

Reading: coordinates are ``X * scale + offset`` in float64; colour is scaled to 8 bit (16-bit
when any value is above 255, see :func:`pointcrack3d.io._common.scale_rgb`); ``intensity`` and
``classification`` are offered to the default name lookup (so classification becomes labels);
other standard dimensions are kept in ``fields`` under laspy's names unless they are all zero;
extra-bytes dimensions are kept under their own names.

Writing: LAS 1.4, point format 7 (with rgb, stored as ``value * 257``) or 6. Per axis, the
finest power-of-ten scale (down to 1e-6) whose int32 range covers the cloud is used, with an
integer offset (a cloud read from LAS keeps the file's scale and offset when they still fit).
Labels go to ``classification`` when they are all in 0..255, intensity to the uint16
``intensity`` when it holds whole numbers in 0..65535; otherwise they are stored as extra bytes
(``scalar_label`` int32, ``scalar_intensity`` float32), and intensity goes to LAS's own
``intensity`` too, mapped linearly from its range onto 0..65535 so that other LAS tools see it
(the range is in the VLR; reading back takes the exact values of the extra bytes). Extra
fields matching a standard dimension name go there; all others become extra-bytes dimensions in
their own dtype. A small VLR (user id ``pointcrack3d``) records which attributes were written,
so an absent attribute reads back as absent.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import laspy
import numpy as np

from pointcrack3d.cloud import PointCloud
from pointcrack3d.errors import BadInputError
from pointcrack3d.io._common import assemble, check_count

_VLR_USER = "pointcrack3d"
_SKIP = {"X", "Y", "Z", "red", "green", "blue"}
_CHUNK = 1_000_000


class LasLayout:
    """What a LAS header says about reading its points: the dimensions to offer, whether it
    has colour, and the attributes record our writer left (None for another writer's file).
    """

    def __init__(self, header) -> None:
        fmt = header.point_format
        self.standard = [d for d in fmt.standard_dimension_names if d not in _SKIP]
        self.extra = list(fmt.extra_dimension_names)
        self.has_rgb = "red" in fmt.dimension_names
        self.compressed = header.are_points_compressed
        self.written = None
        for vlr in header.vlrs:
            if vlr.user_id == _VLR_USER:
                try:
                    self.written = json.loads(bytes(vlr.record_data).decode("utf-8"))
                except ValueError:
                    self.written = None
        self.meta = {"las_version": str(header.version), "las_point_format": fmt.id,
                     "las_scales": list(map(float, header.scales)),
                     "las_offsets": list(map(float, header.offsets))}  # fmt: skip

    @property
    def format(self) -> str:
        return "laz" if self.compressed else "las"

    def columns(self, chunk) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
        """xyz (float64), raw rgb (uint16 or None) and the other columns of a point record."""
        xyz = np.column_stack([chunk.x, chunk.y, chunk.z]).astype(np.float64)
        rgb = None
        if self.has_rgb:
            rgb = np.column_stack([chunk.red, chunk.green, chunk.blue]).astype(np.uint16)
        return xyz, rgb, {d: np.array(chunk[d]) for d in [*self.standard, *self.extra]}

    def keep(self, columns: dict[str, np.ndarray], nonzero: set[str]) -> None:
        """Drop from ``columns`` the standard dimensions the file does not really hold: those
        our writer did not record, or in another writer's file those all zero (``nonzero``:
        the dimensions with a value other than 0 anywhere in the file)."""
        keep_standard = None if self.written is None else set(self.written.get("standard", []))
        for d in self.standard:
            if d in ("intensity", "classification") and self.written is None:
                continue
            if (d not in keep_standard) if keep_standard is not None else (d not in nonzero):
                del columns[d]

    def rgb_kept(self) -> bool:
        return self.has_rgb and (self.written is None or self.written.get("rgb", True))


def open_las(path: Path):
    """laspy's reader of ``path`` and the file's point count, checked against its size."""
    size = path.stat().st_size
    try:
        # Extended VLRs are not needed, and their 64-bit lengths would let a damaged header
        # ask for any amount of memory.
        reader = laspy.open(path, read_evlrs=False)
    except (laspy.LaspyException, ValueError, OSError, EOFError, MemoryError) as exc:
        raise BadInputError(path, f"not a readable LAS/LAZ file ({exc})") from None
    header = reader.header
    count = int(header.point_count)
    available = size - header.offset_to_point_data
    # a compressed point takes at least a few bits; 64x is far beyond real LAZ ratios
    check_count(path, count, available * (64 if header.are_points_compressed else 1),
                header.point_format.size, "point count")  # fmt: skip
    return reader, count


def las_chunks(path: Path, reader, count: int, chunk_points: int):
    """The point records of an open LAS reader, ``chunk_points`` at a time; a damaged body
    or a count short of the header's is one :class:`BadInputError`."""
    read = 0
    try:
        for chunk in reader.chunk_iterator(chunk_points):
            read += len(chunk)
            yield chunk
    except (laspy.LaspyException, ValueError, OSError, EOFError, RuntimeError,
            MemoryError) as exc:  # fmt: skip
        raise BadInputError(path, f"corrupt or truncated point data ({exc})") from None
    if read != count:
        raise BadInputError(path, f"truncated: header says {count} points, read {read}")


def read_las(path: str | os.PathLike[str], **mapping) -> PointCloud:
    """Read a ``.las`` or ``.laz`` file into a PointCloud.

    Args:
        path: The file.
        **mapping: Field choices passed on to :func:`pointcrack3d.io._common.assemble`.

    Raises:
        BadInputError: Not a LAS file, truncated body, header count beyond the file, no points.
    """
    path = Path(path)
    reader, count = open_las(path)
    with reader:
        layout = LasLayout(reader.header)
        parts: dict[str, list[np.ndarray]] = {d: [] for d in [*layout.standard, *layout.extra]}
        xyz_parts, rgb_parts = [], []
        for chunk in las_chunks(path, reader, count, _CHUNK):
            xyz, rgb, columns = layout.columns(chunk)
            xyz_parts.append(xyz)
            if rgb is not None:
                rgb_parts.append(rgb)
            for d, values in columns.items():
                parts[d].append(values)
    columns = {d: np.concatenate(p) if p else np.empty(0) for d, p in parts.items()}
    layout.keep(columns, {d for d, v in columns.items() if v.any()})
    xyz = np.concatenate(xyz_parts) if xyz_parts else np.empty((0, 3))
    rgb = None
    if layout.rgb_kept():
        rgb = np.concatenate(rgb_parts) if rgb_parts else np.empty((0, 3), np.uint16)
    return assemble(path, layout.format, columns, xyz=xyz, rgb=rgb, meta=dict(layout.meta),
                    **mapping)  # fmt: skip


def _scale_offset(lo: np.ndarray, hi: np.ndarray, meta: dict) -> tuple[np.ndarray, np.ndarray]:
    limit = 2**31 - 2
    old_s, old_o = meta.get("las_scales"), meta.get("las_offsets")
    if old_s is not None and old_o is not None:
        s, o = np.asarray(old_s, float), np.asarray(old_o, float)
        if (
            (s > 0).all()
            and (np.abs(lo - o) / s < limit).all()
            and (np.abs(hi - o) / s < limit).all()
        ):
            return s, o
    offset = np.floor(lo)
    scale = np.empty(3)
    for axis in range(3):
        span = hi[axis] - offset[axis]
        k = 6
        while k > -9 and span / 10.0**-k >= limit:
            k -= 1
        scale[axis] = 10.0**-k
    return scale, offset


class LasSummary:
    """What a LAS header needs of the whole cloud: the coordinates' range, whether intensity
    and labels fit LAS's own fields, and intensity's range; gathered a chunk at a time."""

    def __init__(self) -> None:
        self.lo, self.hi = np.full(3, np.inf), np.full(3, -np.inf)
        self.intensity_fits = self.labels_fit = True
        self.intensity_span = [np.inf, -np.inf]

    @classmethod
    def of(cls, cloud: PointCloud) -> LasSummary:
        summary = cls()
        summary.update(cloud)
        return summary

    def update(self, cloud: PointCloud) -> None:
        """Add a chunk of the cloud."""
        if len(cloud):
            self.lo = np.minimum(self.lo, cloud.xyz.min(axis=0))
            self.hi = np.maximum(self.hi, cloud.xyz.max(axis=0))
        if cloud.intensity is not None:
            self.intensity_fits &= _fits(cloud.intensity, 0, 65535)
            finite = cloud.intensity[np.isfinite(cloud.intensity)]
            if finite.size:
                lo, hi = self.intensity_span
                self.intensity_span = [min(lo, float(finite.min())), max(hi, float(finite.max()))]
        if cloud.labels is not None:
            self.labels_fit &= _fits(cloud.labels, 0, 255)


def _fits(values: np.ndarray, lo: float, hi: float, whole: bool = True) -> bool:
    if values.size == 0:
        return True
    if whole and values.dtype.kind == "f" and not np.array_equal(values, np.round(values)):
        return False
    return bool(values.min() >= lo and values.max() <= hi)


def _scaled_intensity(values: np.ndarray, span: list[float]) -> np.ndarray:
    """Intensity that is not whole numbers in 0..65535 mapped linearly from its finite range
    ``span`` onto 0..65535 (NaN to 0), for LAS's own field."""
    finite = np.isfinite(values)
    lo, hi = span
    scale = 65535.0 / (hi - lo) if hi > lo else 0.0
    scaled = np.where(finite, np.round((np.where(finite, values, lo) - lo) * scale), 0)
    return scaled.clip(0, 65535).astype(np.uint16)


class LasPlan:
    """The header of a LAS file for a cloud like ``template`` with the whole cloud's
    ``summary``, and its point records, a chunk at a time (see the module docstring)."""

    def __init__(self, template: PointCloud, path: Path, summary: LasSummary) -> None:
        self.path = path
        fmt_id = 7 if template.rgb is not None else 6
        header = laspy.LasHeader(point_format=fmt_id, version="1.4")
        lo = np.where(np.isfinite(summary.lo), summary.lo, 0.0)
        hi = np.where(np.isfinite(summary.hi), summary.hi, 0.0)
        self.scale, self.offset = _scale_offset(lo, hi, template.meta)
        header.scales, header.offsets = self.scale, self.offset
        standard_names = set(header.point_format.standard_dimension_names) - _SKIP
        record: dict = {"rgb": template.rgb is not None, "standard": []}
        self.std: dict[str, object] = {}  # LAS name -> how to get the values from a chunk
        self.extra: dict[str, object] = {}
        self.header_intensity = None
        self.summary = summary
        if template.intensity is not None:
            if summary.intensity_fits:
                self.std["intensity"] = lambda c: c.intensity.astype(np.uint16)
            else:
                self.extra["scalar_intensity"] = lambda c: c.intensity
                lo, hi = summary.intensity_span
                self.header_intensity = [lo, hi] if lo <= hi else [0.0, 0.0]
                record["intensity_scaled_from"] = [float(v) for v in self.header_intensity]
        if template.labels is not None:
            if summary.labels_fit:
                self.std["classification"] = lambda c: c.labels.astype(np.uint8)
            else:
                self.extra["scalar_label"] = lambda c: c.labels
        if template.instance is not None:
            self.extra["instance"] = lambda c: c.instance
        dims = {n.lower() for n in header.point_format.dimension_names}
        for name in template.fields:
            get = _field_getter(name)
            if name in standard_names:
                if name in self.std:
                    raise BadInputError(path, f"field '{name}' clashes with the LAS {name}")
                self.std[name] = get
            elif name in self.extra or name.lower() in dims:
                raise BadInputError(path, f"field '{name}' clashes with a LAS dimension name")
            elif len(name.encode("utf-8")) > 32:
                raise BadInputError(path, f"field name '{name}' is longer than LAS's 32 bytes")
            else:
                self.extra[name] = get
        params = []
        for name, get in self.extra.items():
            value = get(template)
            if value.dtype.kind not in "iuf" or value.dtype.itemsize > 8:
                raise BadInputError(path, f"field '{name}' has dtype {value.dtype}, not storable")
            shape = value.shape[1:]
            if len(shape) > 1 or (shape and not 1 <= shape[0] <= 3):
                raise BadInputError(path, f"field '{name}' has shape {value.shape}; LAS extra "
                                    "bytes hold 1 to 3 values per point")  # fmt: skip
            type_str = (f"{shape[0]}" if shape else "") + value.dtype.str[1:]
            params.append(laspy.ExtraBytesParams(name=name, type=type_str))
        if params:
            header.add_extra_dims(params)
        record["standard"] = sorted(self.std)
        header.vlrs.append(laspy.VLR(_VLR_USER, 1, "attributes written",
                                     json.dumps(record).encode("utf-8")))  # fmt: skip
        self.header = header

    def points(self, cloud: PointCloud) -> laspy.ScaleAwarePointRecord:
        """The point records of ``cloud`` (the whole cloud or a chunk of it)."""
        points = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=self.header)
        ints = np.round((cloud.xyz - self.offset) / self.scale)
        points.X, points.Y, points.Z = (ints[:, k].astype(np.int32) for k in range(3))
        if cloud.rgb is not None:
            rgb16 = cloud.rgb.astype(np.uint16) * 257
            points.red, points.green, points.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
        for name, get in {**self.std, **self.extra}.items():
            try:
                points[name] = get(cloud)
            except (OverflowError, ValueError, TypeError) as exc:
                raise BadInputError(
                    self.path, f"field '{name}' does not fit LAS '{name}' ({exc})"
                ) from None
        if self.header_intensity is not None:
            points.intensity = _scaled_intensity(cloud.intensity, self.header_intensity)
        return points


def _field_getter(name: str):
    def get(cloud: PointCloud) -> np.ndarray:
        value = cloud.fields[name]
        return value.astype(np.uint8) if value.dtype == np.bool_ else value

    return get


def write_las(cloud: PointCloud, path: str | os.PathLike[str], *, compressed: bool) -> Path:
    """Write ``cloud`` as LAS 1.4 (or LAZ when ``compressed``) to exactly ``path``."""
    path = Path(path)
    plan = LasPlan(cloud, path, LasSummary.of(cloud))
    las = laspy.LasData(plan.header)
    las.points = plan.points(cloud)
    with open(path, "wb") as f:
        las.write(f, do_compress=compressed, laz_backend=laz_backend() if compressed else None)
    return path


def laz_backend():
    """lazrs compressing on every core where it can (the same bytes as on one, 1.6 times as
    fast on two), else on one."""
    parallel = laspy.LazBackend.LazrsParallel
    return parallel if parallel.is_available() else laspy.LazBackend.Lazrs
