"""Simulated terrestrial laser scans of cracked rock, with per-point crack labels and instances.

The paper's scans are not public, so the project makes its own (see ``docs/synthetic_*.png``).
A scene is one or more rock panels (a cliff patch, or the walls and roof of a tunnel section),
each a height field with multi-scale relief, ledges with sharp concave corners, pits and vugs,
and curved, sometimes branching cracks carved as grooves several times deeper than wide. One
or more scanners cast a spherical grid of rays at it, so crack interiors are occluded and
sparse. Colour is albedo x shading x occlusion; albedo carries mineral bands, lichen and dark
stains or wet patches as dark as crack interiors, so "darkest points" is not a crack rule.

Typical use::

    scene = make_scene("train", seed=3)
    scene.cloud, scene.cracks    # labelled cloud, one CrackTruth per crack
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from pointcrack3d.cloud import PointCloud, concatenate
from pointcrack3d.errors import BadInputError
from pointcrack3d.synth import scanner
from pointcrack3d.synth.recipes import _panel_sizes, _Recipe, _recipe, _section
from pointcrack3d.synth.surface import (
    F_ALB,
    F_AO,
    F_GU,
    F_GV,
    F_H0,
    F_OPEN,
    VEIN_COLOURS,
    CrackPath,
    Panel,
    add_ledges,
    add_pits,
    albedo,
    carve_crack,
    concrete_albedo,
    fractal_relief,
    mortar_joints,
    occlusion,
    paint_traces,
    random_trace,
    value_noise,
    width_profile,
)


@dataclass(frozen=True)
class CrackTruth:
    """The true geometry of one simulated crack.

    Attributes:
        id: Instance id in ``cloud.instance`` (1..K).
        length_m: Length along the surface of the trace, branches included, in metres.
        width_max_m: Largest opening width along the crack.
        width_mean_m: Length-weighted mean opening width (tapering ends included).
        n_points: Points of the scene labelled with this id.
        trace: Main polyline on the unbroken surface, (K, 3) float64 world coordinates.
        widths: Opening width at each trace vertex, (K,) metres.
        branches: Polylines of the branches, each (M, 3), starting on the main trace.
        branch_widths: Opening widths along each branch, each (M,).
        depth_max_m: Deepest point of the groove below the unbroken surface.
    """

    id: int
    length_m: float
    width_max_m: float
    width_mean_m: float
    n_points: int
    trace: np.ndarray
    widths: np.ndarray
    branches: tuple[np.ndarray, ...] = ()
    branch_widths: tuple[np.ndarray, ...] = ()
    depth_max_m: float = 0.0


@dataclass
class Scene:
    """A simulated scan and its ground truth.

    Attributes:
        cloud: xyz, rgb, intensity, labels (1 crack / 0 surface), instance (0 / 1..K).
        cracks: One :class:`CrackTruth` per instance id, in id order.
        meta: How the scene was made (preset, seed, kind, scanner positions, ...).
    """

    cloud: PointCloud
    cracks: list[CrackTruth]
    meta: dict[str, Any] = field(default_factory=dict)

    def crack_table(self) -> list[dict]:
        """One row per crack: id, n_points, centroid, length, widths, depth, trend, plunge."""
        cloud = self.cloud
        k = len(self.cracks)
        counts = np.bincount(cloud.instance, minlength=k + 1).astype(float)
        sums = [
            np.bincount(cloud.instance, weights=cloud.xyz[:, a], minlength=k + 1) for a in range(3)
        ]
        rows = []
        for c in self.cracks:
            n = max(counts[c.id], 1.0)
            trend, plunge = _trend_plunge(np.vstack([c.trace, *c.branches]))
            rows.append(
                {
                    "id": c.id,
                    "n_points": c.n_points,
                    "centroid_x": sums[0][c.id] / n,
                    "centroid_y": sums[1][c.id] / n,
                    "centroid_z": sums[2][c.id] / n,
                    "length_m": c.length_m,
                    "width_max_m": c.width_max_m,
                    "width_mean_m": c.width_mean_m,
                    "depth_max_m": c.depth_max_m,
                    "n_branches": len(c.branches),
                    "trend_deg": trend,
                    "plunge_deg": plunge,
                }
            )
        return rows


def _trend_plunge(points: np.ndarray) -> tuple[float, float]:
    """Trend (degrees clockwise from +y) and plunge of the principal direction of ``points``."""
    centred = points - points.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    if axis[2] > 0:
        axis = -axis
    trend = math.degrees(math.atan2(axis[0], axis[1])) % 360.0
    plunge = math.degrees(math.asin(min(1.0, -axis[2])))
    return trend, plunge


def _rotation(yaw_deg: float, tilt_deg: float) -> np.ndarray:
    y, t = math.radians(yaw_deg), math.radians(tilt_deg)
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    return rz @ rx


def _poses(r: _Recipe, rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Panel origins and axes (columns e_u, e_v, e_n) in the canonical, unrotated frame."""
    if r.kind == "cliff":
        axes = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]).T  # u east, v up, n toward -y
        return [np.zeros(3)], [axes]
    origins, frames = [], []
    half = r.size[2] / 2
    for a, b in _section(r):
        e_u = np.array([0.0, 1.0, 0.0])
        e_v = np.array([b[0] - a[0], 0.0, b[1] - a[1]])
        e_v /= np.linalg.norm(e_v)
        frames.append(np.stack([e_u, e_v, np.cross(e_u, e_v)], axis=1))
        origins.append(np.array([a[0], -half, a[1]]))
    return origins, frames


def _build_panel(
    r: _Recipe,
    rng: np.random.Generator,
    origin: np.ndarray,
    axes: np.ndarray,
    size: tuple[float, float],
) -> Panel:
    shape = (int(round(size[0] / r.cell)) + 1, int(round(size[1] / r.cell)) + 1)
    area_share = size[0] * size[1] / max(sum(a * b for a, b in _panel_sizes(r)), 1e-9)
    joints = None
    if r.material == "rock":
        h0 = fractal_relief(
            rng, shape, r.cell, r.relief_rms, wl_max=min(0.8, max(size) / 1.5), hurst=0.65
        )
        add_ledges(
            rng, h0, r.cell, int(round(r.n_ledges * area_share)) + (r.kind == "cliff"), (0.02, 0.12)
        )
        add_pits(rng, h0, r.cell, int(round(r.n_pits * area_share)), (0.006, 0.05))
    else:  # cast surface: gentle waviness, fine roughness, bug holes
        h0 = fractal_relief(rng, shape, r.cell, r.relief_rms, wl_max=0.4, hurst=0.8)
        add_pits(rng, h0, r.cell, int(round(2 * r.n_pits * area_share)), (0.002, 0.008))
        if r.material == "masonry":
            joints = mortar_joints(rng, shape, r.cell)
            h0 -= joints
    h0 -= np.float32(h0.mean())
    fields_ = np.zeros((8,) + shape, dtype=np.float32)
    fields_[F_H0] = h0
    fields_[F_OPEN] = -3 * r.cell
    return Panel(
        origin=origin,
        axes=axes,
        size=size,
        cell=r.cell,
        h=h0.copy(),
        fields=fields_,
        instance=np.zeros(shape, dtype=np.int32),
        joints=joints,
    )


def _add_crack(r: _Recipe, rng: np.random.Generator, panel: Panel, crack_id: int) -> None:
    size = np.array(panel.size)
    length = float(np.exp(rng.uniform(*np.log(r.length_range))))
    length = min(length, 0.9 * float(np.hypot(*size)))
    w_lo, w_hi = r.width_range
    w_max = float(np.exp(rng.uniform(np.log(w_lo), np.log(max(w_lo, min(w_hi, length / 6))))))
    heading = rng.uniform(0, 2 * np.pi)
    start = rng.uniform(0.1, 0.9, 2) * size - 0.5 * length * np.array(
        [np.cos(heading), np.sin(heading)]
    )
    start = np.clip(start, 0.05 * size, 0.95 * size)
    step = max(r.cell, 0.004)
    uv = random_trace(rng, start, heading, length, size, step)
    widths = width_profile(rng, len(uv), w_max)
    if r.material == "rock":  # a groove several times deeper than wide
        paths = [CrackPath(uv, widths, rng.uniform(3.0, 6.0), rng.uniform(1.5, 6.0))]
    else:  # a damaged zone a fraction as deep as wide, rough (see _finish_panel)
        paths = [CrackPath(uv, widths, rng.uniform(0.04, 0.2), rng.uniform(1.5, 3.0))]
    if rng.random() < 0.35 and len(uv) > 8:
        j = int(rng.integers(len(uv) // 4, 3 * len(uv) // 4))
        local = uv[min(j + 1, len(uv) - 1)] - uv[max(j - 1, 0)]
        angle = math.atan2(local[1], local[0]) + rng.choice([-1, 1]) * rng.uniform(0.4, 1.0)
        b_uv = random_trace(rng, uv[j], angle, length * rng.uniform(0.2, 0.6), size, step)
        if len(b_uv) > 3:
            b_w = width_profile(rng, len(b_uv), widths[j] * rng.uniform(0.4, 0.9), start_open=True)
            paths.append(CrackPath(b_uv, b_w, paths[0].depth_ratio, paths[0].shape))
    panel.cracks[crack_id] = paths
    for p in paths:
        carve_crack(panel, crack_id, p, depth_cap=1.0)
    if r.material != "rock":  # the open crack along the middle of the damaged zone
        core = rng.uniform(0.05, 0.2)
        for p in paths:
            narrow = np.maximum(p.widths * core, 0.5 * panel.cell)
            carve_crack(panel, crack_id, CrackPath(p.uv, narrow, rng.uniform(2.0, 5.0), 4.0), 0.1)


def _finish_panel(r: _Recipe, rng: np.random.Generator, panel: Panel) -> None:
    damaged = None
    if r.material != "rock":  # damaged zones: broken, rough, exposing darker aggregate
        damaged = (panel.instance > 0) & (panel.fields[F_OPEN] > 0)
        rough = np.abs(value_noise(rng, panel.h.shape, panel.cell, rng.uniform(0.008, 0.03)))
        amp = np.float32(rng.uniform(0.001, 0.005))
        panel.h[damaged] -= amp * rough[damaged]
    gu, gv = np.gradient(panel.h, panel.cell)
    panel.fields[F_GU], panel.fields[F_GV] = gu, gv
    panel.fields[F_AO] = occlusion(panel.h, panel.cell)
    if r.material == "rock":
        alb = albedo(rng, panel.h.shape, panel.cell, dark_share=0.25)
    else:
        alb = concrete_albedo(rng, panel.h.shape, panel.cell, dark_share=rng.uniform(0.1, 0.3))
        if panel.joints is not None:  # mortar: its own shade of grey
            mortar = (panel.joints > 0)[None] * np.float32(rng.uniform(-0.15, 0.15))
            alb = np.clip(alb * (1 + mortar), 0.02, 1.0)
        aggregate = value_noise(rng, panel.h.shape, panel.cell, 0.01)
        dark = rng.uniform(0.1, 0.6)
        shade = 1 - dark * np.clip(0.8 + 0.3 * aggregate, 0.3, 1.3)
        alb[:, damaged] *= shade[damaged]
    if r.n_veins:
        area = panel.size[0] * panel.size[1]
        n = int(rng.poisson(r.n_veins * area / 6.0))
        paint_traces(rng, alb, panel.cell, n, (0.001, 0.008), (0.2, 2.0), VEIN_COLOURS)
    panel.fields[F_ALB : F_ALB + 3] = alb


def _scanner_positions(
    r: _Recipe, rng: np.random.Generator, panels: list[Panel], rot: np.ndarray
) -> list[np.ndarray]:
    out = []
    if r.kind == "tunnel":
        half = r.size[2] / 2
        for k in range(r.n_scans):
            y = 0.0 if r.n_scans == 1 else (-0.6 + 1.2 * k / (r.n_scans - 1)) * half
            local = np.array([rng.uniform(-0.1, 0.1) * r.size[0], y, rng.uniform(1.4, 1.8)])
            out.append(rot @ local)
        return out
    p = panels[0]
    centre = p.to_world(np.array([[p.size[0] / 2, p.size[1] / 2, 0.0]]))[0]
    normal = p.axes[:, 2]
    flat = np.array([normal[0], normal[1], 0.0])
    corners = p.to_world(
        np.array([[0, 0, 0], [p.size[0], 0, 0], [0, p.size[1], 0], [p.size[0], p.size[1], 0]])
    )
    for k in range(r.n_scans):
        dist = rng.uniform(*r.distance)
        phi = math.radians(rng.uniform(-15, 15) if k == 0 else rng.uniform(-40, 40))
        if np.linalg.norm(flat) < 0.3:  # nearly horizontal rock: look down at it
            out.append(centre + dist * normal + rng.normal(0, 0.3, 3))
            continue
        n_h = flat / np.linalg.norm(flat)
        side = np.cross([0.0, 0.0, 1.0], n_h)
        pos = centre + dist * (math.cos(phi) * n_h + math.sin(phi) * side)
        pos[2] = corners[:, 2].min() + rng.uniform(1.4, 1.8)
        out.append(pos)
    return out


def _scan(
    r: _Recipe,
    rng: np.random.Generator,
    panels: list[Panel],
    position: np.ndarray,
    ref_range: float,
) -> PointCloud:
    """One scan from ``position``: rays, hits, labels, colour, intensity, dropped weak returns."""
    corners = []
    for p in panels:
        for hz in (float(p.h.min()), float(p.h.max())):
            uvh = np.array(
                [[0, 0, hz], [p.size[0], 0, hz], [0, p.size[1], hz], [p.size[0], p.size[1], hz]]
            )
            corners.append(p.to_world(uvh))
    corners = np.vstack(corners)
    step = r.spacing / ref_range
    az, elev = scanner.ray_grid(position, corners, step, full_circle=r.kind == "tunnel")
    rows = max(1, int(2_000_000 // max(az.size, 1)))
    exposure = rng.uniform(0.88, 1.12) * rng.uniform(0.97, 1.03, 3)
    parts = []
    for e0 in range(0, elev.size, rows):
        dirs = scanner.directions(az, elev[e0 : e0 + rows])
        for p, (idx, t, hit) in zip(panels, scanner.cast(panels, position, dirs), strict=True):
            if idx.size == 0:
                continue
            parts.append(
                _points(r, rng, p, position, dirs[idx] @ p.axes, t, hit, exposure, ref_range)
            )
    if not parts:
        raise BadInputError(None, "the simulated scanner saw no rock; check size and distance")
    return concatenate(parts)


def _points(
    r: _Recipe,
    rng: np.random.Generator,
    p: Panel,
    position: np.ndarray,
    d: np.ndarray,
    t: np.ndarray,
    hit: np.ndarray,
    exposure: np.ndarray,
    ref_range: float,
) -> PointCloud:
    f = scanner.sample_fields(p.fields, p.cell, np.ascontiguousarray(hit[:, :2]))
    normal = np.stack([-f[:, F_GU], -f[:, F_GV], np.ones(len(f), np.float32)], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    cos = np.clip(-(d * normal).sum(axis=1), 0.0, 1.0)
    alb = f[:, F_ALB : F_ALB + 3]
    lum = alb @ np.array([0.30, 0.59, 0.11], dtype=np.float32)
    signal = lum * cos * (ref_range / t) ** 2
    keep = rng.random(len(t)) < np.clip((signal - 0.004) / 0.03, 0.0, 1.0)
    f, d, t, hit, cos, alb, lum = (
        f[keep],
        d[keep],
        t[keep],
        hit[keep],
        cos[keep],
        alb[keep],
        lum[keep],
    )
    n = len(t)
    # truth: inside a crack opening and below the unbroken surface
    iu = np.clip(np.rint(hit[:, 0] / p.cell).astype(np.int64), 0, p.h.shape[0] - 1)
    jv = np.clip(np.rint(hit[:, 1] / p.cell).astype(np.int64), 0, p.h.shape[1] - 1)
    inside = (f[:, F_OPEN] > 0) & (hit[:, 2] < f[:, F_H0] - 0.25 * p.cell)
    instance = np.where(inside, p.instance[iu, jv], 0).astype(np.int32)
    labels = (instance > 0).astype(np.int32)
    shade = (0.5 + 0.5 * cos) * f[:, F_AO]
    rgb = 255.0 * alb * (shade[:, None] * exposure[None, :]) + rng.normal(0, 3.0, (n, 3))
    intensity = 0.9 * lum * (0.15 + 0.85 * cos) * (ref_range / t) ** 2 + rng.normal(0, 0.015, n)
    noisy = t + rng.normal(0, r.range_noise, n)  # range noise
    o = p.axes.T @ (position - p.origin)
    xyz = p.to_world(o + noisy[:, None] * d)
    return PointCloud(
        xyz=xyz,
        rgb=np.clip(np.rint(rgb), 0, 255).astype(np.uint8),
        intensity=np.clip(intensity, 0.0, 1.0).astype(np.float32),
        labels=labels,
        instance=instance,
    )


def _truths(
    panels: list[Panel], counts: np.ndarray, new_id: np.ndarray, offset: np.ndarray
) -> list[CrackTruth]:
    out = []
    for p in panels:
        for cid, paths in sorted(p.cracks.items()):
            if new_id[cid] == 0:
                continue
            lines, widths, lengths = [], [], []
            for path in paths:
                h0 = scanner.sample_fields(
                    p.fields[F_H0 : F_H0 + 1], p.cell, np.ascontiguousarray(path.uv)
                )
                lines.append(p.to_world(np.column_stack([path.uv, h0[:, 0]])) + offset)
                widths.append(np.asarray(path.widths, dtype=np.float64))
                lengths.append(np.linalg.norm(np.diff(lines[-1], axis=0), axis=1))
            seg_w = np.concatenate([(w[1:] + w[:-1]) / 2 for w in widths])
            seg_l = np.concatenate(lengths)
            depth = max(float(np.minimum(pa.depth_ratio * pa.widths.max(), 1.0)) for pa in paths)
            out.append(
                CrackTruth(
                    id=int(new_id[cid]),
                    length_m=float(seg_l.sum()),
                    width_max_m=float(max(w.max() for w in widths)),
                    width_mean_m=float((seg_w * seg_l).sum() / max(seg_l.sum(), 1e-12)),
                    n_points=int(counts[cid]),
                    trace=lines[0],
                    widths=widths[0],
                    branches=tuple(lines[1:]),
                    branch_widths=tuple(widths[1:]),
                    depth_max_m=depth,
                )
            )
    return sorted(out, key=lambda c: c.id)


def make_scene(preset: str = "tiny", seed: int = 0, **overrides: Any) -> Scene:
    """Simulate a labelled laser scan of cracked rock; the same arguments give the same scene.

    Presets: ``tiny`` (a ~1 m² cliff patch, 2-3 cracks, <= 50 k points), ``train`` (6 m², 15
    cracks, ~0.5 M points), ``benchmark`` (40 m², 60 cracks, ~10 M points). Overrides: ``kind``
    ("cliff" or "tunnel"), ``size`` (cliff (width, height); tunnel (width, height, length)),
    ``n_cracks``, ``spacing`` (point spacing at the nominal range, m), ``cell`` (height-field
    grid, m), ``n_scans``, ``distance`` (scanner range interval, m), ``width_range``,
    ``length_range``, ``n_ledges``, ``n_pits``, ``survey_offset`` ((x, y, z) or True),
    ``orientation`` ((yaw_deg, tilt_deg); default drawn from the seed).

    Raises:
        ConfigError: an unknown preset, kind or override, or an impossible value.
    """
    r = _recipe(preset, overrides)
    rng = np.random.default_rng(seed)
    yaw = r.orientation[0] if r.orientation else rng.uniform(0, 360)
    if len(r.orientation) > 1:
        tilt = r.orientation[1]
    else:
        tilt = rng.uniform(-8, 15) if r.kind == "cliff" else rng.uniform(-5, 5)
    rot = _rotation(yaw, tilt)
    origins, frames = _poses(r, rng)
    panels = [
        _build_panel(r, rng, rot @ o, rot @ a, s)
        for o, a, s in zip(origins, frames, _panel_sizes(r), strict=True)
    ]
    areas = np.array([p.size[0] * p.size[1] for p in panels])
    owners = rng.choice(len(panels), size=r.n_cracks, p=areas / areas.sum())
    for cid, k in enumerate(owners, start=1):
        _add_crack(r, rng, panels[k], cid)
    for p in panels:
        _finish_panel(r, rng, p)
    positions = _scanner_positions(r, rng, panels, rot)
    ref_range = float(np.mean(r.distance)) if r.kind == "cliff" else 0.45 * float(r.size[0])
    cloud = concatenate([_scan(r, rng, panels, pos, ref_range) for pos in positions])
    # ids of cracks that no scan saw are dropped; the others are renumbered 1..K in order
    counts = np.bincount(cloud.instance, minlength=r.n_cracks + 1)
    seen = counts > 0
    seen[0] = False
    new_id = np.zeros(r.n_cracks + 1, dtype=np.int32)
    new_id[seen] = np.arange(1, int(seen.sum()) + 1)
    cloud.instance = new_id[cloud.instance]
    units = _intensity_units(r, rng, cloud)
    offset = np.asarray(r.survey_offset or (0.0, 0.0, 0.0), dtype=np.float64)
    cloud.xyz += offset
    cracks = _truths(panels, counts, new_id, offset)
    meta = {
        "source": "pointcrack3d.synthetic",
        "preset": preset,
        "seed": int(seed),
        "kind": r.kind,
        "recipe": {f.name: getattr(r, f.name) for f in fields(r)},
        "orientation_deg": [float(yaw), float(tilt)],
        "scanner_positions": [(pos + offset).tolist() for pos in positions],
    }
    if units != "unit":
        meta["intensity_units"] = units
    cloud.meta.update(meta)
    return Scene(cloud=cloud, cracks=cracks, meta=meta)


def _intensity_units(r: _Recipe, rng: np.random.Generator, cloud: PointCloud) -> str:
    """Write ``cloud.intensity`` (0..1) in the recipe's units, as scanners do; returns them."""
    units = r.intensity_units
    if units == "random":
        units = ("unit", "counts", "las", "db")[int(rng.integers(4))]
    i = cloud.intensity.astype(np.float64)
    if units == "counts":  # a scanner's own integer counts over an offset, e.g. 1600..3600
        i = np.rint(rng.uniform(1000, 3000) * i + rng.uniform(0, 2000))
    elif units == "las":
        i = np.rint(65535 * i)
    elif units == "db":  # a signed logarithmic reflectance
        i = 10 * np.log10(np.maximum(i, 1e-3)) + rng.uniform(-5, 5)
    cloud.intensity = i.astype(np.float32)
    return units


def scene_from_config(config: Any) -> Scene:
    """:func:`make_scene` driven by a :class:`pointcrack3d.config.SynthConfig`."""
    overrides = {
        f.name: getattr(config, f.name)
        for f in fields(config)
        if f.name not in ("preset", "seed", "panels")
    }
    return make_scene(config.preset, config.seed, **overrides)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_crack_truth(
    scene: Scene,
    csv_path: str | Path,
    json_path: str | Path | None = None,
    *,
    overwrite: bool = False,
) -> list[Path]:
    """Write the crack table as CSV (and JSON, which also holds the traces), atomically.

    Returns:
        The paths written.
    """
    return write_truth_rows(
        scene.crack_table(), scene.cracks, scene.meta, csv_path, json_path, overwrite=overwrite
    )


def write_truth_rows(
    rows: list[dict],
    cracks: list[CrackTruth],
    meta: dict,
    csv_path: str | Path,
    json_path: str | Path | None = None,
    *,
    overwrite: bool = False,
) -> list[Path]:
    """:func:`write_crack_truth` of table ``rows`` and their ``cracks`` (one each)."""
    from pointcrack3d.io.atomic import atomic_path

    columns = (
        list(rows[0]) if rows else ["id", "n_points", "length_m", "width_max_m", "width_mean_m"]
    )
    written = []
    with atomic_path(csv_path, overwrite=overwrite) as tmp:
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)
    written.append(Path(csv_path))
    if json_path is not None:
        doc = {
            "meta": _plain(meta),
            "cracks": [
                {
                    **row,
                    "trace": c.trace.tolist(),
                    "widths": c.widths.tolist(),
                    "branches": [b.tolist() for b in c.branches],
                    "branch_widths": [w.tolist() for w in c.branch_widths],
                }
                for row, c in zip(rows, cracks, strict=True)
            ],
        }
        with atomic_path(json_path, overwrite=overwrite) as tmp:
            Path(tmp).write_text(json.dumps(doc, indent=1))
        written.append(Path(json_path))
    return written
