"""Whole crack instances on hand-made crack fields with exact answers: gaps joined, branches
kept, crossings and parallel cracks apart, and the traces measured."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.cluster import cluster_cracks
from pointcrack3d.config import DetectionParams
from pointcrack3d.errors import ConfigError
from pointcrack3d.joining import join_gaps
from pointcrack3d.measure import measure_cracks

#: Δ_H, Δ_r, Δ_n, with gap joining and trace splitting on.
PARAMS = DetectionParams(0.5, 0.02, 5, join_gap=0.1, join_angle=30.0, split_angle=45.0)


def band(a, b, width: float = 0.012, spacing: float = 0.004) -> np.ndarray:
    """Points on a grid ``spacing`` apart filling a straight crack ``width`` wide from a to b
    (in the plane z = 0)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    length = float(np.linalg.norm(b - a))
    along = (b - a) / length
    across = np.array([-along[1], along[0]])
    s, u = np.meshgrid(
        np.arange(0.0, length + 1e-9, spacing),
        np.arange(-width / 2, width / 2 + 1e-9, spacing),
        indexing="ij",
    )
    xy = a + s.reshape(-1, 1) * along + u.reshape(-1, 1) * across
    return np.column_stack([xy, np.zeros(len(xy))])


def ids_of(xyz: np.ndarray, params: DetectionParams = PARAMS) -> np.ndarray:
    return cluster_cracks(xyz, np.ones(len(xyz)), params)


def test_a_straight_crack_with_a_5_cm_hole_is_one_crack():
    xyz = band((0, 0), (1, 0))
    xyz = xyz[~((xyz[:, 0] > 0.45) & (xyz[:, 0] < 0.5))]
    assert ids_of(xyz, DetectionParams(0.5, 0.02, 5)).max() == 2  # single linkage: two pieces
    ids = ids_of(xyz)
    assert np.unique(ids).tolist() == [1]
    (row,) = measure_cracks(xyz, ids)
    assert row.n_branches == 0
    assert row.length_m == pytest.approx(1.0, abs=0.03)


def test_a_gap_wider_than_join_gap_stays_open():
    xyz = band((0, 0), (1, 0))
    xyz = xyz[~((xyz[:, 0] > 0.4) & (xyz[:, 0] < 0.55))]
    assert ids_of(xyz).max() == 2


def test_a_y_shaped_crack_is_one_crack_with_one_branch():
    angle = np.radians(60)
    tip = (0.5 + 0.45 * np.cos(angle), 0.45 * np.sin(angle))
    xyz = np.vstack([band((0, 0), (1, 0)), band((0.5, 0.006), tip)])
    ids = ids_of(xyz)
    assert np.unique(ids).tolist() == [1]
    (row,) = measure_cracks(xyz, ids)
    assert row.n_branches == 1 and len(row.traces) == 2
    assert row.length_m == pytest.approx(1.0, abs=0.03)
    assert row.total_length_m == pytest.approx(1.45, abs=0.05)


def test_two_cracks_crossing_at_60_degrees_are_two():
    one = band((0, 0), (1, 0))
    c, s = np.cos(np.pi / 3), np.sin(np.pi / 3)
    two = band((0.5 - 0.5 * c, -0.5 * s), (0.5 + 0.5 * c, 0.5 * s))
    xyz = np.vstack([one, two])
    ids = ids_of(xyz)
    assert ids.max() == 2
    # Away from the crossing, each crack's points are one instance, the two different.
    far = np.linalg.norm(xyz[:, :2] - [0.5, 0.0], axis=1) > 0.03
    first = np.unique(ids[: len(one)][far[: len(one)]])
    second = np.unique(ids[len(one) :][far[len(one) :]])
    assert first.size == 1 and second.size == 1 and first[0] != second[0]
    rows = measure_cracks(xyz, ids)
    assert [r.length_m for r in rows] == pytest.approx([1.0, 1.0], abs=0.03)


def test_two_parallel_cracks_3_cm_apart_are_two():
    xyz = np.vstack([band((0, 0), (1, 0)), band((0, 0.042), (1, 0.042))])
    ids = ids_of(xyz)
    assert ids.max() == 2
    assert np.unique(ids[xyz[:, 1] < 0.02]).size == 1


def test_join_gaps_joins_end_to_end_and_never_sideways():
    pieces = [band((0, 0), (0.3, 0)), band((0.36, 0), (0.7, 0)), band((0.0, 0.05), (0.3, 0.05))]
    xyz = np.vstack(pieces)
    labels = np.repeat(np.arange(3), [len(p) for p in pieces])
    out = join_gaps(xyz, labels, 0.1, 30.0)
    assert out.tolist() == np.repeat([0, 0, 1], [len(p) for p in pieces]).tolist()
    # Off, or a gap wider than allowed: nothing joins.
    assert (join_gaps(xyz, labels, 0.0, 30.0) == labels).all()
    assert (join_gaps(xyz, labels, 0.05, 30.0) == labels).all()


def test_join_gaps_does_not_depend_on_the_order_of_the_points():
    rng = np.random.default_rng(4)
    pieces = [band((0, 0), (0.3, 0)), band((0.36, 0.01), (0.7, 0.03)), band((0.2, 0.2), (0.5, 0.4))]
    xyz = np.vstack(pieces) + rng.normal(0, 0.0005, (sum(map(len, pieces)), 3))
    ids = ids_of(xyz)
    perm = rng.permutation(len(xyz))
    np.testing.assert_array_equal(ids_of(xyz[perm]), ids[perm])


@pytest.mark.parametrize(
    ("field", "value"), [("join_gap", -0.1), ("join_angle", 0.0), ("join_angle", 90.0)]
)
def test_bad_join_values_are_refused_by_name(field, value):
    with pytest.raises(ConfigError, match=field):
        DetectionParams(**{field: value})


def _ends_reference(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One piece's ends and outward directions, point by point (slow and obvious)."""
    from pointcrack3d.joining import END_REACH

    centre = pts.mean(axis=0)
    a = pts[np.argmax([np.sum((p - centre) ** 2) for p in pts])]
    b = pts[np.argmax([np.sum((p - a) ** 2) for p in pts])]
    reach = min(END_REACH, 0.5 * float(np.linalg.norm(b - a)))
    ends, dirs = np.stack([a, b]), []
    for end in ends:
        near = np.array([p for p in pts if np.sum((p - end) ** 2) <= reach**2])
        if len(near) < 3:
            near = pts
        axis = np.linalg.eigh(np.cov(near.T))[1][:, 2]
        out = end - near.mean(axis=0)
        if not out.any():
            out = end - centre
        dirs.append(axis if axis @ out >= 0 else -axis)
    return ends, np.array(dirs)


def test_piece_ends_match_a_point_by_point_reference_on_random_pieces():
    from pointcrack3d.joining import piece_ends

    rng = np.random.default_rng(11)
    for trial in range(10):
        n = int(rng.integers(1, 6))
        sizes = rng.integers(3, 60, n)
        pieces = [
            rng.normal(0, 1, 3)
            + np.outer(np.linspace(0, rng.uniform(0.05, 0.6), k), rng.normal(0, 1, 3))
            + rng.normal(0, 0.003, (k, 3))
            for k in sizes
        ]
        labels = np.repeat(np.arange(n), sizes)
        perm = rng.permutation(labels.size)
        ends, dirs = piece_ends(np.vstack(pieces)[perm], labels[perm], n)
        for p, piece in enumerate(pieces):
            want_ends, want_dirs = _ends_reference(piece)
            np.testing.assert_allclose(ends[p], want_ends, atol=1e-12, err_msg=str(trial))
            np.testing.assert_allclose(np.abs(dirs[p] @ want_dirs.T).diagonal(), 1, atol=1e-9)
            np.testing.assert_allclose(dirs[p], want_dirs, atol=1e-6, err_msg=str(trial))
