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


def read_las(path: str | os.PathLike[str], **mapping) -> PointCloud:
    """Read a ``.las`` or ``.laz`` file into a PointCloud.

    Args:
        path: The file.
        **mapping: Field choices passed on to :func:`pointcrack3d.io._common.assemble`.

    Raises:
        BadInputError: Not a LAS file, truncated body, header count beyond the file, no points.
    """
    path = Path(path)
    size = path.stat().st_size
    try:
        # Extended VLRs are not needed, and their 64-bit lengths would let a damaged header
        # ask for any amount of memory.
        reader = laspy.open(path, read_evlrs=False)
    except (laspy.LaspyException, ValueError, OSError, EOFError, MemoryError) as exc:
        raise BadInputError(path, f"not a readable LAS/LAZ file ({exc})") from None
    with reader:
        header = reader.header
        count = int(header.point_count)
        point_size = header.point_format.size
        compressed = header.are_points_compressed
        available = size - header.offset_to_point_data
        # a compressed point takes at least a few bits; 64x is far beyond real LAZ ratios
        check_count(path, count, available * (64 if compressed else 1),
                    point_size, "point count")  # fmt: skip
        fmt = header.point_format
        standard = [d for d in fmt.standard_dimension_names if d not in _SKIP]
        extra = list(fmt.extra_dimension_names)
        has_rgb = "red" in fmt.dimension_names
        parts: dict[str, list[np.ndarray]] = {d: [] for d in [*standard, *extra]}
        xyz_parts, rgb_parts = [], []
        read = 0
        try:
            for chunk in reader.chunk_iterator(_CHUNK):
                xyz_parts.append(np.column_stack([chunk.x, chunk.y, chunk.z]).astype(np.float64))
                if has_rgb:
                    rgb_parts.append(
                        np.column_stack([chunk.red, chunk.green, chunk.blue]).astype(np.uint16)
                    )
                for d in parts:
                    parts[d].append(np.array(chunk[d]))
                read += len(chunk)
        except (laspy.LaspyException, ValueError, OSError, EOFError, RuntimeError,
                MemoryError) as exc:  # fmt: skip
            raise BadInputError(path, f"corrupt or truncated point data ({exc})") from None
        if read != count:
            raise BadInputError(path, f"truncated: header says {count} points, read {read}")
        written = None
        for vlr in header.vlrs:
            if vlr.user_id == _VLR_USER:
                try:
                    written = json.loads(bytes(vlr.record_data).decode("utf-8"))
                except ValueError:
                    written = None
        scales, offsets = list(map(float, header.scales)), list(map(float, header.offsets))
        version = str(header.version)
    columns = {d: np.concatenate(p) if p else np.empty(0) for d, p in parts.items()}
    keep_standard = None if written is None else set(written.get("standard", []))
    for d in standard:
        if d in ("intensity", "classification") and written is None:
            continue
        if keep_standard is not None:
            if d not in keep_standard:
                del columns[d]
        elif not columns[d].any():
            del columns[d]
    xyz = np.concatenate(xyz_parts) if xyz_parts else np.empty((0, 3))
    rgb = None
    if has_rgb and (written is None or written.get("rgb", True)):
        rgb = np.concatenate(rgb_parts) if rgb_parts else np.empty((0, 3), np.uint16)
    meta = {"las_version": version, "las_point_format": fmt.id,
            "las_scales": scales, "las_offsets": offsets}  # fmt: skip
    return assemble(path, "laz" if compressed else "las", columns, xyz=xyz, rgb=rgb, meta=meta,
                    **mapping)  # fmt: skip


def _scale_offset(xyz: np.ndarray, meta: dict) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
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


def _fits(values: np.ndarray, lo: float, hi: float, whole: bool = True) -> bool:
    if values.size == 0:
        return True
    if whole and values.dtype.kind == "f" and not np.array_equal(values, np.round(values)):
        return False
    return bool(values.min() >= lo and values.max() <= hi)


def _scaled_intensity(values: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """Intensity that is not whole numbers in 0..65535 mapped linearly onto 0..65535 (its
    finite range; NaN to 0), for LAS's own field, and that range."""
    finite = np.isfinite(values)
    lo = float(values[finite].min()) if finite.any() else 0.0
    hi = float(values[finite].max()) if finite.any() else 0.0
    scale = 65535.0 / (hi - lo) if hi > lo else 0.0
    scaled = np.where(finite, np.round((np.where(finite, values, lo) - lo) * scale), 0)
    return scaled.astype(np.uint16), [lo, hi]


def write_las(cloud: PointCloud, path: str | os.PathLike[str], *, compressed: bool) -> Path:
    """Write ``cloud`` as LAS 1.4 (or LAZ when ``compressed``) to exactly ``path``."""
    path = Path(path)
    fmt_id = 7 if cloud.rgb is not None else 6
    header = laspy.LasHeader(point_format=fmt_id, version="1.4")
    scale, offset = _scale_offset(cloud.xyz, cloud.meta)
    header.scales, header.offsets = scale, offset
    standard_names = set(header.point_format.standard_dimension_names) - _SKIP
    record = {"rgb": cloud.rgb is not None, "standard": []}
    std: dict[str, np.ndarray] = {}
    extra: dict[str, np.ndarray] = {}
    header_intensity = None
    if cloud.intensity is not None:
        if _fits(cloud.intensity, 0, 65535):
            std["intensity"] = cloud.intensity.astype(np.uint16)
        else:
            extra["scalar_intensity"] = cloud.intensity
            scaled, span = _scaled_intensity(cloud.intensity)
            header_intensity = scaled  # for other LAS tools; read back from the extra bytes
            record["intensity_scaled_from"] = span
    if cloud.labels is not None:
        if _fits(cloud.labels, 0, 255):
            std["classification"] = cloud.labels.astype(np.uint8)
        else:
            extra["scalar_label"] = cloud.labels
    if cloud.instance is not None:
        extra["instance"] = cloud.instance
    for name, value in cloud.fields.items():
        if value.dtype == np.bool_:
            value = value.astype(np.uint8)
        if name in standard_names:
            if name in std:
                raise BadInputError(path, f"field '{name}' clashes with the LAS {name}")
            std[name] = value
        elif name in extra or name.lower() in {
            n.lower() for n in header.point_format.dimension_names
        }:
            raise BadInputError(path, f"field '{name}' clashes with a LAS dimension name")
        elif len(name.encode("utf-8")) > 32:
            raise BadInputError(path, f"field name '{name}' is longer than LAS's 32 bytes")
        else:
            extra[name] = value
    params = []
    for name, value in extra.items():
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
    record["standard"] = sorted(std)
    header.vlrs.append(laspy.VLR(_VLR_USER, 1, "attributes written",
                                 json.dumps(record).encode("utf-8")))  # fmt: skip
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
    ints = np.round((cloud.xyz - offset) / scale)
    las.X, las.Y, las.Z = (ints[:, k].astype(np.int32) for k in range(3))
    if cloud.rgb is not None:
        rgb16 = cloud.rgb.astype(np.uint16) * 257
        las.red, las.green, las.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    for name, value in {**std, **extra}.items():
        try:
            las[name] = value
        except (OverflowError, ValueError, TypeError) as exc:
            raise BadInputError(path, f"field '{name}' does not fit LAS '{name}' ({exc})") from None
    if header_intensity is not None:
        las.intensity = header_intensity
    backend = laspy.LazBackend.Lazrs if compressed else None
    with open(path, "wb") as f:
        las.write(f, do_compress=compressed, laz_backend=backend)
    return path
