"""Tests of crack measurement on synthetic cracks of known length, width and orientation."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pointcrack3d.errors import BadInputError, OutputExistsError
from pointcrack3d.measure import CrackMeasure, measure_cracks, write_crack_table

SPACING = 0.005


def strip_2d(length: float, width: float, arc_radius: float | None, seed: int = 0) -> np.ndarray:
    """Points at ~5 mm spacing filling a straight or circular-arc strip, centreline length L."""
    rng = np.random.default_rng(seed)
    s = np.arange(SPACING / 2, length, SPACING)
    v = np.arange(-width / 2 + SPACING / 2, width / 2, SPACING)
    s, v = (a.ravel() for a in np.meshgrid(s, v))
    if arc_radius is None:
        uv = np.column_stack([s, v])
    else:
        ang = s / arc_radius
        uv = np.column_stack([(arc_radius + v) * np.cos(ang), (arc_radius + v) * np.sin(ang)])
    return uv + rng.normal(0, 0.0005, uv.shape)


def on_plane(uv: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Map (n, 2) plane coordinates to 3D along the orthonormal in-plane axes a, b."""
    return uv[:, :1] * a + uv[:, 1:] * b


def _one_crack(crack: np.ndarray, surface: np.ndarray, with_surface: bool = True) -> CrackMeasure:
    """The measure of crack points ``crack`` in a scan of them and ``surface``."""
    xyz = np.vstack([crack, surface])
    ids = np.r_[np.ones(len(crack), dtype=int), np.zeros(len(surface), dtype=int)]
    (row,) = measure_cracks(xyz, ids, surface_xyz=surface if with_surface else None)
    return row


VERTICAL = (np.array([1.0, 0, 0]), np.array([0, 0, 1.0]))
_R = Rotation.from_euler("xyz", [35, -20, 60], degrees=True).as_matrix()
TILTED = (_R[:, 0], _R[:, 1])


@pytest.mark.parametrize("width", [0.01, 0.05, 0.2])
@pytest.mark.parametrize("arc", [None, 1.2])
@pytest.mark.parametrize("plane", [VERTICAL, TILTED], ids=["vertical", "tilted"])
def test_length_and_width_of_known_strips(width, arc, plane):
    length = 2.0 if width == 0.2 else 1.0
    xyz = on_plane(strip_2d(length, width, arc), *plane)
    (row,) = measure_cracks(xyz, np.ones(len(xyz), dtype=np.int32))
    assert row.id == 1 and row.n_points == len(xyz)
    assert row.length_m == pytest.approx(length, rel=0.10)
    tol = max(0.25 * width, 0.005)
    assert abs(row.width_mean_m - width) <= tol
    assert abs(row.width_max_m - width) <= tol
    assert row.width_max_m >= row.width_mean_m
    assert math.isnan(row.mean_prob)


def test_length_follows_the_trace_not_the_bounding_box():
    # A half circle of radius 0.5: trace length pi/2, bounding-box diagonal about 1.1.
    xyz = on_plane(strip_2d(math.pi * 0.5, 0.03, 0.5), *TILTED)
    (row,) = measure_cracks(xyz, np.ones(len(xyz), dtype=int))
    assert row.length_m == pytest.approx(math.pi / 2, rel=0.05)


def test_invariant_under_rigid_motion_and_survey_translation():
    xyz = on_plane(strip_2d(1.0, 0.05, 1.0), *TILTED)
    ids = np.ones(len(xyz), dtype=int)
    (ref,) = measure_cracks(xyz, ids)
    rot = Rotation.from_euler("zyx", [123, 17, -41], degrees=True).as_matrix()
    shift = np.array([5e5, 7e6, 312.0])
    moved = xyz @ rot.T + shift
    (row,) = measure_cracks(moved, ids)
    assert row.length_m == pytest.approx(ref.length_m, rel=0.03)
    assert row.width_mean_m == pytest.approx(ref.width_mean_m, rel=0.05)
    assert row.width_max_m == pytest.approx(ref.width_max_m, rel=0.10)
    centroid = np.array([row.centroid_x, row.centroid_y, row.centroid_z])
    np.testing.assert_allclose(centroid, xyz.mean(axis=0) @ rot.T + shift, atol=1e-6)


def test_orientation_trend_and_plunge():
    trend, plunge = math.radians(30.0), math.radians(20.0)
    d = np.array([math.sin(trend) * math.cos(plunge), math.cos(trend) * math.cos(plunge)])
    along = np.append(d, -math.sin(plunge))
    across = np.cross(along, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    xyz = on_plane(strip_2d(1.0, 0.02, None), along, across)
    # Flipping the direction of the samples must not change the answer (an axis, not a vector).
    for pts in (xyz, -xyz):
        (row,) = measure_cracks(pts, np.ones(len(pts), dtype=int))
        assert row.trend_deg == pytest.approx(30.0, abs=1.0)
        assert row.plunge_deg == pytest.approx(20.0, abs=1.0)
    # A vertical crack plunges 90; a horizontal one along x has plunge 0.
    vertical = on_plane(strip_2d(1.0, 0.02, None), *VERTICAL[::-1])
    (row,) = measure_cracks(vertical, np.ones(len(vertical)))
    assert row.plunge_deg == pytest.approx(90.0, abs=1.0)
    (row,) = measure_cracks(vertical[:, [2, 1, 0]], np.ones(len(vertical)))
    # Near-horizontal: the downward end decides between trend 90 and 270.
    assert min(abs(row.trend_deg - 90.0), abs(row.trend_deg - 270.0)) < 1.0
    assert row.plunge_deg < 1.0


def test_deep_crack_needs_the_surface_plane():
    # Opening 3 cm wide, 10 cm deep into a horizontal surface; crack points fill the opening.
    uv = strip_2d(1.0, 0.03, None)
    depth = np.arange(0.0, 0.1, SPACING)
    crack = np.vstack([np.column_stack([uv, np.full(len(uv), -z)]) for z in depth])
    g = np.arange(-0.2, 1.2, 0.01)
    sx, sy = (a.ravel() for a in np.meshgrid(g, np.arange(-0.2, 0.2, 0.01)))
    outside = np.abs(sy) > 0.015
    surface = np.column_stack([sx[outside], sy[outside], np.zeros(outside.sum())])
    row = _one_crack(crack, surface)
    assert abs(row.width_mean_m - 0.03) <= 0.0075
    assert row.length_m == pytest.approx(1.0, rel=0.10)
    assert row.plunge_deg < 2.0


@pytest.mark.parametrize("width", [0.02, 0.04, 0.1])
def test_narrow_deep_walls_keep_the_scan_spacing(width):
    # A scanner sees a deep crack as its two walls, sampled every 5 mm down their slope. Seen
    # from above, a wall 30 cm deep and half the opening wide squeezes that spacing to under a
    # millimetre across the crack, while it stays 5 mm along it: the opening must still be
    # measured at the scan's own spacing. (Steep walls put points right at the lips, so the
    # width comes out up to one spacing wide: 1 cm here measures 1.57 cm.)
    depth = 0.3
    s = np.arange(SPACING / 2, 1.0, SPACING)
    slope = math.hypot(width / 2, depth)
    t = np.arange(0.0, slope, SPACING) / slope  # 0 at the lip, 1 at the bottom
    s, t = (a.ravel() for a in np.meshgrid(s, t))
    walls = [np.column_stack([s, side * (width / 2) * (1 - t), -depth * t]) for side in (-1, 1)]
    crack = np.vstack(walls)
    g = np.arange(-0.2, 1.2, SPACING)
    sx, sy = (a.ravel() for a in np.meshgrid(g, np.arange(-0.2, 0.2, SPACING)))
    outside = np.abs(sy) > width / 2
    surface = np.column_stack([sx[outside], sy[outside], np.zeros(outside.sum())])
    row = _one_crack(crack, surface)
    tol = max(0.25 * width, 0.005)
    assert abs(row.width_mean_m - width) <= tol
    assert abs(row.width_max_m - width) <= tol
    assert row.length_m == pytest.approx(1.0, rel=0.10)


def test_several_cracks_probs_and_order():
    a = on_plane(strip_2d(1.0, 0.02, None), *VERTICAL)
    b = on_plane(strip_2d(0.5, 0.05, None, seed=1), *VERTICAL) + [0, 3.0, 0]
    xyz = np.vstack([b, a])
    ids = np.r_[np.full(len(b), 2), np.full(len(a), 1)]
    probs = np.r_[np.full(len(b), 0.8), np.full(len(a), 0.6)]
    xyz = np.vstack([xyz, [[9.0, 9, 9]]])
    ids, probs = np.r_[ids, 0], np.r_[probs, 0.1]
    rows = measure_cracks(xyz, ids, probs)
    assert [r.id for r in rows] == [1, 2]
    assert [r.n_points for r in rows] == [len(a), len(b)]
    assert rows[0].mean_prob == pytest.approx(0.6) and rows[1].mean_prob == pytest.approx(0.8)
    assert rows[1].centroid_y == pytest.approx(3.0, abs=1e-3)
    assert rows[0].length_m == pytest.approx(1.0, rel=0.1)
    assert rows[1].length_m == pytest.approx(0.5, rel=0.1)


def test_rows_do_not_depend_on_the_threads():
    rng = np.random.default_rng(4)
    parts = [on_plane(strip_2d(rng.uniform(0.2, 1.0), rng.uniform(0.01, 0.05), None, seed=k),
                      *VERTICAL) + [0, 2.0 * k, 0] for k in range(6)]  # fmt: skip
    surface = rng.uniform(-0.5, 12.0, (3000, 3)) * [0.0, 1.0, 1.0]
    xyz = np.vstack([*parts, surface])
    ids = np.concatenate([np.full(len(p), k + 1) for k, p in enumerate(parts)] + [np.zeros(3000)])
    probs = rng.uniform(0.5, 1.0, len(xyz))
    one = measure_cracks(xyz, ids, probs, surface_xyz=surface, threads=1)
    assert [r.id for r in one] == [1, 2, 3, 4, 5, 6]
    for threads in (2, 3, 8):
        rows = measure_cracks(xyz, ids, probs, surface_xyz=surface, threads=threads)
        assert rows == one  # the table's columns (traces are not compared by ==)
        for a, b in zip(rows, one, strict=True):
            assert len(a.traces) == len(b.traces)
            for ta, tb in zip(a.traces, b.traces, strict=True):
                np.testing.assert_array_equal(ta, tb)


def test_tiny_and_empty_cracks():
    assert measure_cracks(np.zeros((3, 3)), np.zeros(3)) == []
    (one,) = measure_cracks(np.ones((1, 3)), np.ones(1))
    assert one.n_points == 1 and one.length_m == 0.0
    (two,) = measure_cracks(np.array([[0.0, 0, 0], [0.1, 0, 0]]), np.ones(2))
    assert two.length_m == pytest.approx(0.0, abs=0.2)


def test_bad_input():
    with pytest.raises(BadInputError, match="crack_ids"):
        measure_cracks(np.zeros((3, 3)), np.zeros(2))
    with pytest.raises(BadInputError, match="xyz"):
        measure_cracks(np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(BadInputError, match="probs"):
        measure_cracks(np.zeros((3, 3)), np.zeros(3), probs=np.zeros(4))
    for bad in (-0.1, math.nan):
        with pytest.raises(BadInputError, match="lip_reach"):
            measure_cracks(np.zeros((3, 3)), np.zeros(3), lip_reach=bad)


def test_write_crack_table_round_trip(tmp_path):
    rows = [
        CrackMeasure(1, 20, 5e5 + 0.125, 7e6, 3.5, 1.0, 1.4, 1, 0.01, 0.02, 45.0, 10.0, 0.7),
        CrackMeasure(2, 21, 1.0, 2.0, 3.0, 0.5, 0.5, 0, 0.03, 0.04, 350.0, 80.0, math.nan),
    ]
    csv_path, json_path = tmp_path / "cracks.csv", tmp_path / "cracks.json"
    write_crack_table(rows, csv_path, json_path)
    table = list(csv.DictReader(csv_path.open()))
    assert list(table[0]) == [
        "id", "n_points", "centroid_x", "centroid_y", "centroid_z", "length_m",
        "total_length_m", "n_branches", "width_mean_m", "width_max_m", "trend_deg", "plunge_deg",
        "mean_prob",
    ]  # fmt: skip
    assert float(table[0]["centroid_x"]) == 5e5 + 0.125 and table[1]["mean_prob"] == "nan"
    assert table[0]["n_branches"] == "1" and float(table[0]["total_length_m"]) == 1.4
    data = json.loads(json_path.read_text())
    assert data[0]["id"] == 1 and data[0]["centroid_y"] == 7e6 and data[1]["mean_prob"] is None
    with pytest.raises(OutputExistsError):
        write_crack_table(rows, csv_path, tmp_path / "other.json")
    assert not (tmp_path / "other.json").exists()
    write_crack_table([], csv_path, json_path, overwrite=True)
    assert csv_path.read_text().strip().split(",")[0] == "id"
    assert len(csv_path.read_text().strip().splitlines()) == 1
    assert json.loads(json_path.read_text()) == []


def test_surface_near_is_a_tight_superset_of_the_surface_within_radius():
    from scipy.spatial import cKDTree

    from pointcrack3d.measure import surface_near

    rng = np.random.default_rng(4)
    xyz = rng.uniform(-1, 1, (20000, 3)) + np.array([5e5, 7e6, 100.0])
    crack = np.linalg.norm(xyz[:, :2] - [5e5 + 0.3, 7e6 - 0.2], axis=1) < 0.1
    near = surface_near(xyz, crack, radius=0.15)
    dist, _ = cKDTree(xyz[crack]).query(xyz[~crack])
    within = xyz[~crack][dist <= 0.15]
    got = {tuple(p) for p in near}
    assert all(tuple(p) in got for p in within)
    far, _ = cKDTree(xyz[crack]).query(near)
    assert far.max() <= 2 * np.sqrt(3) * 0.15
    assert len(near) < (~crack).sum() / 2
    assert surface_near(xyz, np.zeros(len(xyz), bool)).shape == (0, 3)


@pytest.mark.parametrize("dense", [True, False])
def test_surface_near_matches_a_cell_by_cell_reference(monkeypatch, dense):
    import pointcrack3d.measure as measure
    from pointcrack3d.measure import SurfaceCells, surface_near

    # Both ways of looking cells up: a table of the box's cells, and its sorted keys
    monkeypatch.setattr(measure, "DENSE_CELLS", measure.DENSE_CELLS if dense else 0)
    rng = np.random.default_rng(7)
    for trial in range(20):
        r = rng.uniform(0.05, 0.3)
        xyz = rng.normal(0, rng.uniform(0.1, 1.5), (rng.integers(2, 400), 3)) + [300.0, -40.0, 9.0]
        crack = rng.random(len(xyz)) < rng.uniform(0.02, 0.5)
        crack[0] = True
        assert (SurfaceCells(xyz[crack], r)._table is not None) == dense
        odd = np.array([[np.nan, 0, 0], [300.0, np.inf, 9.0], [1e9, -1e9, 0]])
        assert not SurfaceCells(xyz[crack], r).near(odd).any()
        # The documented grid, with its corner two whole cells lower as surface_near puts it
        # (points on a cell boundary then fall in the same cell).
        cells = np.floor((xyz - (xyz[crack].min(axis=0) - 2 * r)) / r).astype(int)
        near = [
            i
            for i in np.flatnonzero(~crack)
            if (np.abs(cells[crack] - cells[i]).max(axis=1) <= 1).any()
        ]
        np.testing.assert_array_equal(surface_near(xyz, crack, radius=r), xyz[near], str(trial))


def test_slab_widths_match_a_station_by_station_reference():
    from pointcrack3d.opening import _Grid, _slab_widths

    rng = np.random.default_rng(3)
    for trial in range(10):
        q = rng.uniform(0, 1, (rng.integers(50, 3000), 2)) * [2.0, 0.1]
        n = int(rng.integers(3, 600))
        trace = np.column_stack([np.linspace(0, 2, n), 0.05 + 0.02 * np.sin(np.linspace(0, 6, n))])
        d_path = rng.uniform(0.0, 0.05, n)
        inner = rng.random(n) < 0.9
        delta, cell = 0.01, 0.004
        # One grid serves every trace of a crack: use it twice.
        grid = _Grid(q, delta * rng.choice([0.5, 1.0, 3.0]))
        _slab_widths(grid, trace[::-1], d_path, inner, delta, 1, cell)
        got = _slab_widths(grid, trace, d_path, inner, delta, 1, cell)
        want = []
        for k in np.flatnonzero(inner):
            t = trace[min(k + 1, n - 1)] - trace[max(k - 1, 0)]
            t = t / np.linalg.norm(t)
            rel = q - trace[k]
            ball = np.linalg.norm(rel, axis=1) <= 2 * d_path[k] + 2 * delta
            off = (rel[:, 1] * t[0] - rel[:, 0] * t[1])[ball & (np.abs(rel @ t) <= delta / 2)]
            if off.size:
                want.append(off.max() - off.min() + cell if off.size >= 2 else delta)
        np.testing.assert_allclose(got, want or [delta], rtol=0, atol=1e-12, err_msg=str(trial))


def _half_seen_opening(width: float, seen: float, gap_at: tuple[float, float] | None = None):
    """A 1 m opening ``width`` wide in a horizontal surface (5 mm grid, |y| < 0.3 m), of which
    a scanner saw only the far wall: crack points on y in [width/2 - seen, width/2], 20 cm
    deep; the rest of the opening holds no point. ``gap_at``: an x range where the surface
    beyond the far lip is missing too (a hole in the scan, no opening)."""
    s = np.arange(SPACING / 2, 1.0, SPACING)
    v = np.arange(width / 2 - seen + SPACING / 2, width / 2, SPACING)
    s, v = (a.ravel() for a in np.meshgrid(s, v))
    crack = np.column_stack([s, v, -0.2 * (v - (width / 2 - seen)) / seen])
    g = np.arange(-0.3, 1.3, SPACING)
    sx, sy = (a.ravel() for a in np.meshgrid(g, np.arange(-0.3, 0.3, SPACING)))
    keep = np.abs(sy) > width / 2
    if gap_at is not None:
        keep &= ~((sx > gap_at[0]) & (sx < gap_at[1]) & (sy > width / 2) & (sy < width / 2 + 0.1))
    surface = np.column_stack([sx[keep], sy[keep], np.zeros(keep.sum())])
    return crack, surface


@pytest.mark.parametrize("width", [0.06, 0.18])
def test_unseen_part_of_an_opening_counts_to_its_lips(width):
    # The crack points span 2 cm of the opening; the lips are `width` apart.
    crack, surface = _half_seen_opening(width, 0.02)
    row = _one_crack(crack, surface)
    tol = max(0.25 * width, 0.005)
    assert abs(row.width_max_m - width) <= tol
    assert abs(row.width_mean_m - width) <= tol
    # Without the surface, or with no reach, only the points are measured: the 2 cm strip.
    alone = _one_crack(crack, surface, with_surface=False)
    assert abs(alone.width_max_m - 0.02) <= 0.005
    xyz = np.vstack([crack, surface])
    ids = np.r_[np.ones(len(crack), dtype=int), np.zeros(len(surface), dtype=int)]
    (unlooked,) = measure_cracks(xyz, ids, surface_xyz=surface, lip_reach=0.0)
    assert abs(unlooked.width_max_m - 0.02) <= 0.005
    # A reach short of the far lip finds no lip within it: no unseen stretch is added.
    (short,) = measure_cracks(xyz, ids, surface_xyz=surface, lip_reach=width - 0.04)
    assert abs(short.width_max_m - 0.02) <= 0.005


def test_a_short_hole_in_the_surface_or_another_crack_is_no_opening():
    # A fully seen 2 cm opening, with a 10 cm deep hole in the surface past one lip for 1 cm
    # of its length (a couple of stations): not an opening.
    crack, surface = _half_seen_opening(0.02, 0.02, gap_at=(0.5, 0.51))
    row = _one_crack(crack, surface)
    assert abs(row.width_max_m - 0.02) <= 0.005
    # Past the lip of a half-seen 8 cm opening lies another crack instead of the surface: the
    # look stops at its points, which are no lip, so only the 2 cm of points are measured.
    crack, surface = _half_seen_opening(0.08, 0.02)
    near_lip = surface[:, 1] < 0
    other = surface[near_lip & (surface[:, 1] > -0.06)]
    rest = surface[~(near_lip & (surface[:, 1] > -0.06))]
    xyz = np.vstack([crack, other, rest])
    ids = np.r_[np.ones(len(crack), int), np.full(len(other), 2), np.zeros(len(rest), int)]
    rows = measure_cracks(xyz, ids, surface_xyz=rest)
    assert abs(rows[0].width_max_m - 0.02) <= 0.005
    # The same opening with that crack's points taken for surface reaches its lip.
    lipped = _one_crack(crack, surface)
    assert abs(lipped.width_max_m - 0.08) <= 0.02


def test_cells_gather_every_point_within_the_radius(monkeypatch):
    import pointcrack3d.measure as measure
    from pointcrack3d.measure import LIP_CELL, _Cells

    rng = np.random.default_rng(5)
    for trial in range(6):
        pts = rng.uniform(-1, 1, (4000, 3)) * [1.0, 0.5, 0.3]
        cells = _Cells(pts, LIP_CELL, 6)
        probe = pts[rng.choice(len(pts), int(rng.integers(1, 40)), replace=False)]
        probe = probe + rng.normal(0, 0.02, probe.shape)
        radius = float(rng.uniform(0.0, 0.3))
        got = cells.near(probe, radius)
        # The dilation in a box of bools equals every cell's offsets gathered
        monkeypatch.setattr(measure, "DENSE_CELLS", 0)
        np.testing.assert_array_equal(cells.near(probe, radius), got)
        monkeypatch.undo()
        cheb = np.abs(pts[:, None, :] - probe[None, :, :]).max(axis=2).min(axis=1)
        assert np.all(np.diff(got) > 0), trial  # each once, in order
        assert set(np.flatnonzero(cheb <= radius)) <= set(got.tolist()), trial
        # No point farther than the radius plus two cells along some axis is gathered.
        assert np.all(cheb[got] <= radius + 2 * LIP_CELL + 1e-9), trial


def test_cells_sort_points_as_a_stable_argsort_of_their_keys(monkeypatch):
    import pointcrack3d.measure as measure
    from pointcrack3d.measure import _Cells

    rng = np.random.default_rng(6)
    for trial in range(6):
        n = int(rng.integers(1, 3000))
        pts = rng.uniform(-2, 2, (n, 3)) * rng.uniform(0.01, 1, 3)
        pts[: n // 3] = pts[n // 3 : 2 * (n // 3)]  # points sharing a cell keep their order
        side, pad = float(rng.uniform(0.01, 0.2)), int(rng.integers(0, 7))
        low = None if trial % 2 else pts.min(axis=0) - rng.uniform(0, 0.5, 3)
        origin = (pts.min(axis=0) if low is None else low) - (pad + 1) * side
        ijk = np.floor((pts - origin) / side).astype(np.int64)
        span = ijk.max(axis=0) + pad + 2
        keys = (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]
        order = np.argsort(keys, kind="stable")
        for dense in (measure.DENSE_CELLS, 0):  # counting sort, then argsort
            monkeypatch.setattr(measure, "DENSE_CELLS", dense)
            cells = _Cells(pts, side, pad, low)
            np.testing.assert_array_equal(cells.span, span)
            np.testing.assert_array_equal(cells.order, order)
            np.testing.assert_array_equal(cells.keys, keys[order])
        monkeypatch.undo()


def test_cells_of_a_part_far_from_the_scan_s_corner_are_not_counted_out(monkeypatch):
    import pointcrack3d.measure as measure
    from pointcrack3d.measure import _Cells

    def no_table(keys, n_keys):
        raise AssertionError(f"a table of {n_keys} cells for {keys.size} points")

    rng = np.random.default_rng(7)
    pts = rng.random((2000, 3))
    low = np.array([-20.0, -20.0, -20.0])  # a crack 20 m from the scan's corner
    want = _Cells(pts, 0.05, 6, low)  # sorted as it may
    monkeypatch.setattr(measure, "_counting_order", no_table)
    got = _Cells(pts, 0.05, 6, low)  # a box of 8e7 cells for 2000 points: argsort
    np.testing.assert_array_equal(got.order, want.order)


def test_measure_refuses_coordinates_that_are_not_finite():
    from pointcrack3d.errors import BadInputError

    xyz = np.random.default_rng(0).random((50, 3))
    ids = np.r_[np.ones(20, int), np.zeros(30, int)]
    bad = xyz.copy()
    bad[3, 1] = np.nan
    with pytest.raises(BadInputError, match="^xyz holds 1 point"):
        measure_cracks(bad, ids)
    with pytest.raises(BadInputError, match="surface_xyz holds 1 point"):
        measure_cracks(xyz, ids, surface_xyz=bad[:30])


def test_looks_for_lips_match_a_tree_reference():
    from scipy.spatial import cKDTree

    from pointcrack3d.opening import _first_stop, _Grid, _nearest_other

    rng = np.random.default_rng(8)
    for trial in range(8):
        pts = rng.uniform(0, 1, (int(rng.integers(20, 2000)), 2)) * [1.0, 0.3]
        pts[:5] = pts[5:10]  # points on top of others
        is_lip = rng.random(len(pts)) < 0.5
        s = float(rng.uniform(0.005, 0.03))
        grid = _Grid(pts, 0.75 * s)
        tree = cKDTree(pts)
        where = np.empty(len(pts), dtype=np.int64)
        where[grid.order] = np.arange(len(pts))
        probe = rng.choice(len(pts), 50)
        np.testing.assert_allclose(
            _nearest_other(*grid.cells(), where[probe]),
            tree.query(pts[probe], k=2)[0][:, 1],
            rtol=1e-12,
            err_msg=str(trial),
        )
        centre = rng.uniform(0, 1, (40, 2)) * [1.0, 0.3]
        normal = rng.normal(size=(40, 2))
        normal /= np.linalg.norm(normal, axis=1)[:, None]
        edge, t = rng.uniform(0, 0.02, 40), 0.5 * s * np.arange(3, 20)
        k, lip = _first_stop(
            *grid.cells(), grid.order, is_lip[grid.order], centre, normal, edge, t, 0.75 * s
        )
        at = centre[:, None] + normal[:, None] * (edge[:, None, None] + t[None, :, None])
        d, i = tree.query(at.reshape(-1, 2), distance_upper_bound=0.75 * s)
        hit = np.isfinite(d).reshape(40, t.size)
        want = np.where(hit.any(axis=1), np.argmax(hit, axis=1), -1)
        np.testing.assert_array_equal(k, want, str(trial))
        first = i.reshape(40, t.size)[np.arange(40), np.maximum(want, 0)]
        np.testing.assert_array_equal(lip[k >= 0], is_lip[first[k >= 0]], str(trial))


def test_grid_orders_points_as_a_stable_argsort_of_their_cells():
    from pointcrack3d.opening import _Grid

    rng = np.random.default_rng(9)
    for trial in range(20):
        n = int(rng.integers(1, 3000))
        pts = rng.normal(size=(n, 2)) * rng.uniform(0.001, 3.0)
        if trial % 2:
            pts = np.round(pts, 2)  # many points on a cell's edge and on top of each other
        side = float(rng.uniform(0.0005, 0.5))
        grid = _Grid(pts, side)
        # the obvious way: floor to cells, rows of cells along x, a stable argsort
        ij = np.floor((pts - pts.min(axis=0)) / grid.side).astype(np.int64)
        ny = ij[:, 1].max() + 1
        key = ij[:, 0] * ny + ij[:, 1]
        order = np.argsort(key, kind="stable")
        np.testing.assert_array_equal(grid.order, order, str(trial))
        np.testing.assert_array_equal(grid.order[grid.where], np.arange(n))
        np.testing.assert_array_equal(grid.pts, pts[order], str(trial))
        np.testing.assert_array_equal(grid.shape, [ij[:, 0].max() + 1, ny])
        size = int(np.prod(grid.shape))
        np.testing.assert_array_equal(
            grid.start, np.concatenate([[0], np.cumsum(np.bincount(key, minlength=size))])
        )


def test_lip_candidates_in_a_box_are_those_whose_projections_lie_in_it():
    from pointcrack3d.measure import _Surroundings

    rng = np.random.default_rng(10)
    for trial in range(6):
        n = int(rng.integers(50, 4000))
        xyz = rng.uniform(-0.5, 0.5, (n, 3)) * [1.0, 1.0, 0.05] + [300.0, -40.0, 12.0]
        ids = rng.integers(0, 4, n)
        env = _Surroundings(0.2)
        env.set_lips(xyz[ids == 0], xyz[ids > 0], ids[ids > 0])
        cid = 2
        pts = env.lip_xyz[env.lip_id == cid]
        axes = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        centroid, normal, in_plane = pts.mean(axis=0), axes[:, 2], axes[:, :2]
        q = (pts - centroid) @ in_plane
        around = env.around(cid, pts, q, (centroid, normal, in_plane))
        lo, hi = q.min(axis=0) - 0.05 * trial, q.max(axis=0) - 0.01 * trial
        xy, surface, _ = around.within(lo, hi)
        # every candidate but the crack's own, projected as the lips are, then boxed
        near = around.near[env.lip_id[around.near] != cid]
        assert len(around) == near.size
        rel = env.lip_xyz[near] - centroid
        all_xy = (rel - np.outer(rel @ normal, normal)) @ in_plane
        box = np.all((all_xy >= lo) & (all_xy <= hi), axis=1)
        np.testing.assert_array_equal(xy, all_xy[box], str(trial))
        np.testing.assert_array_equal(surface, env.lip_id[near][box] == 0)


def test_rows_do_not_depend_on_the_order_of_the_points(monkeypatch):
    import pointcrack3d.measure as measure

    monkeypatch.setattr(measure, "MAX_SURFACE", 1000)  # the planes take a subset of 3000
    rng = np.random.default_rng(7)
    parts = [on_plane(strip_2d(rng.uniform(0.2, 0.6), rng.uniform(0.01, 0.05), 30.0, seed=k),
                      *VERTICAL) + [0, 1.5 * k, 0] for k in range(4)]  # fmt: skip
    surface = rng.uniform(-0.5, 6.0, (3000, 3)) * [0.0, 1.0, 1.0]
    surface[:, 0] = rng.normal(0.0, 0.01, 3000)  # a rough wall: the planes' subset matters
    xyz = np.vstack([*parts, surface])
    ids = np.concatenate([np.full(len(p), k + 1) for k, p in enumerate(parts)] + [np.zeros(3000)])
    probs = rng.uniform(0.5, 1.0, len(xyz))
    want = measure_cracks(xyz, ids, probs, surface_xyz=surface)
    for seed in range(3):
        shuffle, again = np.random.default_rng(seed).permutation(len(xyz)), rng.permutation(3000)
        rows = measure_cracks(
            xyz[shuffle], ids[shuffle], probs[shuffle], surface_xyz=surface[again]
        )
        assert rows == want
        for a, b in zip(rows, want, strict=True):
            for ta, tb in zip(a.traces, b.traces, strict=True):
                np.testing.assert_array_equal(ta, tb)


def test_crack_runs_are_each_crack_s_points_in_scan_order():
    from pointcrack3d.measure import crack_runs

    rng = np.random.default_rng(4)
    for n in (0, 1, 7, 500):
        ids = rng.integers(0, 6, n) * (rng.random(n) < 0.4)
        runs = crack_runs(ids)
        want = [c for c in range(1, 6) if (ids == c).any()]
        assert [c for c, _ in runs] == want
        for c, idx in runs:
            np.testing.assert_array_equal(idx, np.flatnonzero(ids == c))


def test_cracks_are_measured_with_blas_in_one_thread_and_it_is_restored():
    import scipy.linalg  # noqa: F401  (scipy's BLAS as well as numpy's)
    from threadpoolctl import threadpool_info, threadpool_limits

    from pointcrack3d.measure import map_cracks

    def blas_threads():
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    jobs = [(1, np.arange(3)), (2, np.arange(5))]
    with threadpool_limits(limits=2, user_api="blas"):
        before = blas_threads()
        assert before and set(before) == {2}
        for threads in (1, 2):
            seen = map_cracks(lambda job: blas_threads(), jobs, threads, largest_first=True)
            assert seen == [[1] * len(before)] * 2
        assert blas_threads() == before
