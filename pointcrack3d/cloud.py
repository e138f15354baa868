"""The PointCloud container shared by every stage."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from pointcrack3d.errors import BadInputError

#: Names of the built-in per-point attributes; anything else lives in ``PointCloud.fields``.
STANDARD_ATTRIBUTES = ("xyz", "rgb", "intensity", "labels", "instance")


@dataclass(eq=False)
class PointCloud:
    """Points with their attributes, in input order.

    Attributes:
        xyz: Coordinates, (N, 3) float64, in the file's own frame (survey coordinates kept).
        rgb: Colour, (N, 3) uint8, or None.
        intensity: Return intensity, (N,) float32, or None.
        labels: Per-point class, (N,) int32 (0 = surface, 1 = crack), or None.
        instance: Per-point crack instance, (N,) int32 (0 = none, 1..K), or None.
        fields: Any other per-point arrays by name, each with N rows.
        meta: Facts about where the cloud came from (path, format, dropped points, ...).
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    intensity: np.ndarray | None = None
    labels: np.ndarray | None = None
    instance: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float64)
        if self.rgb is not None:
            self.rgb = np.ascontiguousarray(self.rgb, dtype=np.uint8)
        if self.intensity is not None:
            self.intensity = np.ascontiguousarray(self.intensity, dtype=np.float32)
        if self.labels is not None:
            self.labels = np.ascontiguousarray(self.labels, dtype=np.int32)
        if self.instance is not None:
            self.instance = np.ascontiguousarray(self.instance, dtype=np.int32)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def n_points(self) -> int:
        """Number of points N."""
        return len(self)

    def attributes(self) -> dict[str, np.ndarray]:
        """All per-point arrays that are present, standard ones first, by name."""
        out: dict[str, np.ndarray] = {"xyz": self.xyz}
        for name in STANDARD_ATTRIBUTES[1:]:
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        out.update(self.fields)
        return out

    def subset(self, index: np.ndarray | slice) -> PointCloud:
        """The points selected by ``index`` (bool mask, integer indices or slice), in that order."""

        def take(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[index]

        return PointCloud(
            xyz=self.xyz[index],
            rgb=take(self.rgb),
            intensity=take(self.intensity),
            labels=take(self.labels),
            instance=take(self.instance),
            fields={k: v[index] for k, v in self.fields.items()},
            meta=dict(self.meta),
        )

    def with_fields(self, **arrays: np.ndarray) -> PointCloud:
        """A shallow copy with extra (or replaced) per-point fields."""
        return replace(self, fields={**self.fields, **arrays}, meta=dict(self.meta))

    def local_xyz(self, origin: np.ndarray | None = None) -> np.ndarray:
        """Coordinates relative to ``origin`` (default: the minimum corner) as (N, 3) float32.

        The origin is subtracted in float64 before the cast, so survey coordinates (x ~ 5e5,
        y ~ 7e6) keep sub-millimetre detail.
        """
        if origin is None:
            origin = self.xyz.min(axis=0) if len(self) else np.zeros(3)
        return (self.xyz - np.asarray(origin, dtype=np.float64)).astype(np.float32)

    def validate(self, path: str | None = None) -> PointCloud:
        """Check shapes, dtypes and finiteness; raise :class:`BadInputError` naming ``path``."""
        return validate_cloud(self, path)


def validate_cloud(
    cloud: PointCloud, path: str | None = None, *, allow_nonfinite: bool = False
) -> PointCloud:
    """Raise :class:`BadInputError` unless every attribute has N rows and xyz is (N, 3) and
    finite (some points may be NaN or infinite with ``allow_nonfinite``, not all)."""
    where = path or cloud.meta.get("path")
    xyz = cloud.xyz
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise BadInputError(where, f"xyz must have shape (N, 3), got {xyz.shape}")
    n = xyz.shape[0]
    if n == 0:
        raise BadInputError(where, "the cloud has no points")
    bad = int(n - np.count_nonzero(np.isfinite(xyz).all(axis=1)))
    if bad == n or (bad and not allow_nonfinite):
        raise BadInputError(where, f"{bad} points have NaN or infinite coordinates")
    expected = {"rgb": (n, 3), "intensity": (n,), "labels": (n,), "instance": (n,)}
    for name, shape in expected.items():
        value = getattr(cloud, name)
        if value is not None and value.shape != shape:
            raise BadInputError(where, f"{name} must have shape {shape}, got {value.shape}")
    for name, value in cloud.fields.items():
        if name in STANDARD_ATTRIBUTES:
            raise BadInputError(where, f"extra field '{name}' shadows a standard attribute")
        if value.shape[:1] != (n,):
            raise BadInputError(where, f"field '{name}' has {value.shape[0]} rows, expected {n}")
    return cloud


def concatenate(clouds: Sequence[PointCloud]) -> PointCloud:
    """Join clouds end to end; an attribute is kept only if every cloud has it."""
    if not clouds:
        raise ValueError("concatenate needs at least one cloud")

    def join(name: str) -> np.ndarray | None:
        parts = [getattr(c, name) for c in clouds]
        return None if any(p is None for p in parts) else np.concatenate(parts)

    common = set(clouds[0].fields)
    for c in clouds[1:]:
        common &= set(c.fields)
    return PointCloud(
        xyz=np.concatenate([c.xyz for c in clouds]),
        rgb=join("rgb"),
        intensity=join("intensity"),
        labels=join("labels"),
        instance=join("instance"),
        fields={
            k: np.concatenate([c.fields[k] for c in clouds])
            for k in clouds[0].fields
            if k in common
        },
        meta=dict(clouds[0].meta),
    )
