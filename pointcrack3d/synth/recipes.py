"""The simulator's presets: the recipe of a cliff or tunnel scene, and its checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pointcrack3d.errors import ConfigError

#: Survey offset used when one is asked for without a value (easting, northing, height).
DEFAULT_SURVEY_OFFSET = (512000.0, 7010000.0, 100.0)


@dataclass(frozen=True)
class _Recipe:
    """Everything :func:`make_scene` needs; presets fill it, overrides replace single values."""

    kind: str
    size: tuple[float, ...]
    n_cracks: int
    spacing: float
    cell: float
    n_scans: int
    distance: tuple[float, float]
    width_range: tuple[float, float]
    length_range: tuple[float, float]
    n_ledges: int
    n_pits: int
    relief_rms: float
    survey_offset: tuple[float, ...]
    orientation: tuple[float, ...]
    material: str
    intensity_units: str
    n_veins: int
    range_noise: float


_CLIFF = {
    "tiny": dict(
        size=(1.2, 1.0),
        n_cracks=3,
        spacing=0.006,
        cell=0.003,
        distance=(2.5, 3.5),
        width_range=(0.005, 0.10),
        length_range=(0.35, 0.9),
        n_ledges=2,
        n_pits=14,
    ),
    "train": dict(
        size=(3.0, 2.0),
        n_cracks=15,
        spacing=0.0035,
        cell=0.0025,
        distance=(3.0, 5.0),
        width_range=(0.005, 0.35),
        length_range=(0.4, 1.8),
        n_ledges=5,
        n_pits=70,
    ),
    "benchmark": dict(
        size=(8.0, 5.0),
        n_cracks=60,
        spacing=0.0016,
        cell=0.00175,
        distance=(5.0, 6.0),
        width_range=(0.005, 0.35),
        length_range=(0.5, 3.0),
        n_ledges=12,
        n_pits=400,
    ),
}
_TUNNEL = {
    "tiny": dict(
        size=(2.5, 2.5, 0.6),
        n_cracks=3,
        spacing=0.012,
        cell=0.006,
        width_range=(0.005, 0.10),
        length_range=(0.3, 0.8),
        n_ledges=2,
        n_pits=20,
    ),
    "train": dict(
        size=(4.0, 3.5, 2.0),
        n_cracks=15,
        spacing=0.006,
        cell=0.004,
        width_range=(0.005, 0.35),
        length_range=(0.4, 1.8),
        n_ledges=6,
        n_pits=120,
    ),
    "benchmark": dict(
        size=(5.0, 4.5, 6.0),
        n_cracks=60,
        spacing=0.0035,
        cell=0.0025,
        width_range=(0.005, 0.35),
        length_range=(0.5, 2.5),
        n_ledges=16,
        n_pits=500,
    ),
}
PRESETS = ("tiny", "train", "benchmark")
KINDS = ("cliff", "tunnel")
#: Surfaces: rock (relief, ledges, pits; cracks are deep grooves), concrete (flat, bug holes,
#: paint; cracks are shallow rough damaged zones with a narrow deep core, as real damaged
#: concrete is labelled) and masonry (concrete with recessed mortar joints, which are not
#: cracks).
MATERIALS = ("rock", "concrete", "masonry")
#: Intensity as scanners write it: 0..1, FARO-like counts with an offset, LAS 0..65535, or a
#: signed logarithmic (dB-like) value; "random" draws one of these from the seed.
INTENSITY_UNITS = ("unit", "counts", "las", "db", "random")
#: What concrete and masonry change of a preset's values.
_BUILT = dict(relief_rms=0.003, n_ledges=0, width_range=(0.01, 0.2), range_noise=0.001)
OVERRIDES = (
    "kind",
    "size",
    "n_cracks",
    "spacing",
    "cell",
    "n_scans",
    "distance",
    "width_range",
    "length_range",
    "n_ledges",
    "n_pits",
    "survey_offset",
    "orientation",
    "material",
    "intensity_units",
    "n_veins",
    "range_noise",
)


def _recipe(preset: str, overrides: dict[str, Any]) -> _Recipe:
    if preset not in PRESETS:
        raise ConfigError(f"synth preset {preset!r}: expected one of {list(PRESETS)}")
    unknown = sorted(set(overrides) - set(OVERRIDES))
    if unknown:
        raise ConfigError(f"make_scene: unknown override(s) {unknown}; known: {list(OVERRIDES)}")
    kind = overrides.get("kind") or "cliff"
    if kind not in KINDS:
        raise ConfigError(f"synth kind {kind!r}: expected one of {list(KINDS)}")
    material = overrides.get("material") or "rock"
    if material not in MATERIALS:
        raise ConfigError(f"synth material {material!r}: expected one of {list(MATERIALS)}")
    units = overrides.get("intensity_units") or "unit"
    if units not in INTENSITY_UNITS:
        raise ConfigError(
            f"synth intensity_units {units!r}: expected one of {list(INTENSITY_UNITS)}"
        )
    base = dict((_CLIFF if kind == "cliff" else _TUNNEL)[preset])
    base.update(
        kind=kind,
        n_scans=1,
        distance=base.get("distance", (0.0, 0.0)),
        relief_rms=0.03,
        survey_offset=(),
        orientation=(),
        material=material,
        intensity_units=units,
        n_veins=0,
        range_noise=0.002,
    )
    if material != "rock":
        base.update(_BUILT)
    for key, value in overrides.items():
        if value is None or (
            isinstance(value, tuple | list) and not value and key != "survey_offset"
        ):
            continue
        base[key] = value
    offset = base["survey_offset"]
    if offset is True:
        offset = DEFAULT_SURVEY_OFFSET
    base["survey_offset"] = tuple(float(x) for x in (offset or ()))
    recipe = _Recipe(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in base.items()})
    _check(recipe)
    return recipe


def _check(r: _Recipe) -> None:
    dims = 2 if r.kind == "cliff" else 3
    if len(r.size) != dims or min(r.size) <= 0:
        raise ConfigError(
            f"synth size {r.size}: a {r.kind} needs {dims} positive lengths in metres"
        )
    if r.n_veins < 0 or not 0 <= r.range_noise <= 0.05:
        raise ConfigError(
            f"synth n_veins={r.n_veins}, range_noise={r.range_noise}: need >= 0 and 0..0.05 m"
        )
    if r.n_cracks < 0 or r.n_scans < 1:
        raise ConfigError(f"synth n_cracks={r.n_cracks}, n_scans={r.n_scans}: need >= 0 and >= 1")
    if not 0 < r.cell <= 0.05 or not 0 < r.spacing <= 0.2:
        raise ConfigError(
            f"synth cell={r.cell}, spacing={r.spacing}: need 0 < cell <= 0.05 m and "
            "0 < spacing <= 0.2 m"
        )
    if len(r.width_range) != 2 or not 0 < r.width_range[0] <= r.width_range[1]:
        raise ConfigError(f"synth width_range {r.width_range}: need 0 < min <= max (metres)")
    if r.survey_offset and len(r.survey_offset) != 3:
        raise ConfigError(f"synth survey_offset {r.survey_offset}: need three numbers x, y, z")
    if r.orientation and len(r.orientation) not in (1, 2):
        raise ConfigError(f"synth orientation {r.orientation}: need (yaw_deg[, tilt_deg])")
    cells = sum(_panel_cells(s, r.cell) for s in _panel_sizes(r))
    if cells > 6e7:
        raise ConfigError(f"synth: {cells:.3g} grid cells is too many; raise cell or shrink size")


def _panel_cells(size: tuple[float, float], cell: float) -> int:
    return (int(round(size[0] / cell)) + 1) * (int(round(size[1] / cell)) + 1)


def _section(r: _Recipe) -> list[tuple[np.ndarray, np.ndarray]]:
    """Tunnel cross-section as consecutive (x, z) vertex pairs: walls, shoulders, roof."""
    w, h = r.size[0], r.size[1]
    hw = 0.55 * h
    pts = [(-w / 2, 0.0), (-w / 2, hw), (-w / 4, h), (w / 4, h), (w / 2, hw), (w / 2, 0.0)]
    pts = [np.array(p) for p in pts]
    return list(zip(pts[:-1], pts[1:], strict=True))


def _panel_sizes(r: _Recipe) -> list[tuple[float, float]]:
    if r.kind == "cliff":
        return [(float(r.size[0]), float(r.size[1]))]
    return [(float(r.size[2]), float(np.linalg.norm(b - a))) for a, b in _section(r)]
