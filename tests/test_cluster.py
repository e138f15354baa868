"""Tests of crack clustering: exact partition, inclusive radius, ids by size, invariance, and
seeded growth against a shortest-path reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial.distance import pdist, squareform

from pointcrack3d.cluster import (
    cluster_cracks,
    euclidean_clusters,
    grow_clusters,
    split_traces,
)
from pointcrack3d.config import DetectionParams
from pointcrack3d.errors import BadInputError, ConfigError


def brute_force(xyz: np.ndarray, radius: float) -> np.ndarray:
    """Components of the full pairwise graph "distance <= radius" (slow and obvious)."""
    adj = squareform(pdist(xyz)) <= radius
    return connected_components(csr_matrix(adj), directed=False)[1]


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """True when label arrays a and b group the points identically."""
    pairs = np.unique(np.stack([a, b], axis=1), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def test_boundary_is_inclusive():
    xyz = np.array([[0.0, 0, 0], [0.25, 0, 0], [0.5, 0, 0], [0.75, 0, 0]])
    np.testing.assert_array_equal(euclidean_clusters(xyz, 0.25), [0, 0, 0, 0])
    xyz[3, 0] = np.nextafter(0.75, 1.0)  # one ulp beyond the radius
    np.testing.assert_array_equal(euclidean_clusters(xyz, 0.25), [0, 0, 0, 1])
    diag = np.array([[0.0, 0, 0], [0.5, 0.5, 0.5]])  # distance sqrt(0.75)
    assert euclidean_clusters(diag, np.sqrt(0.75) + 1e-12).tolist() == [0, 0]
    assert euclidean_clusters(diag, np.sqrt(0.75) - 1e-12).tolist() == [0, 1]


def test_chain_across_many_cells_and_labels_by_first_point():
    # A chain of points 0.1 apart links end to end; a far point is its own cluster.
    xyz = np.zeros((12, 3))
    xyz[1:11, 0] = np.arange(1, 11) * 0.1
    xyz[0] = [5.0, 5.0, 5.0]
    xyz[11] = [0.0, 0.0, 0.0]
    labels = euclidean_clusters(xyz, 0.1000001)
    assert labels.tolist() == [0] + [1] * 11


@pytest.mark.parametrize("seed", range(6))
def test_matches_single_linkage_and_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 400))
    xyz = rng.uniform(0, 1, (n, 3)) * rng.uniform(0.2, 3, 3)
    radius = float(rng.uniform(0.02, 0.3))
    labels = euclidean_clusters(xyz, radius)
    assert labels.dtype == np.int64 and labels.shape == (n,)
    assert same_partition(labels, brute_force(xyz, radius))
    ref = fcluster(linkage(xyz, "single"), radius, "distance")
    assert same_partition(labels, ref)
    assert set(labels.tolist()) == set(range(labels.max() + 1))


def test_permutation_invariant_and_survey_coordinates():
    rng = np.random.default_rng(7)
    xyz = rng.uniform(0, 2, (2000, 3)) * [1, 1, 0.05] + [5e5, 7e6, 100.0]
    labels = euclidean_clusters(xyz, 0.04)
    perm = rng.permutation(len(xyz))
    labels_p = euclidean_clusters(xyz[perm], 0.04)
    assert same_partition(labels[perm], labels_p)
    assert same_partition(labels, brute_force(xyz - xyz.mean(axis=0), 0.04))


def test_duplicates_empty_and_single():
    assert euclidean_clusters(np.zeros((0, 3)), 0.1).shape == (0,)
    assert euclidean_clusters(np.ones((1, 3)), 0.1).tolist() == [0]
    assert euclidean_clusters(np.ones((5, 3)), 0.1).tolist() == [0] * 5


@pytest.mark.parametrize(
    "xyz, radius",
    [
        (np.zeros((3, 2)), 0.1),
        (np.array([[0.0, 0, np.nan]]), 0.1),
        (np.zeros((3, 3)), 0.0),
        (np.zeros((3, 3)), np.inf),
        (np.array([[0.0, 0, 0], [1e9, 1e9, 1e9]]), 1e-9),
    ],
)
def test_bad_input(xyz, radius):
    with pytest.raises(BadInputError):
        euclidean_clusters(xyz, radius)


def test_cluster_cracks_threshold_min_points_and_size_order():
    # Three groups along x: sizes 3, 5, 3 (all probs 0.9); one point at prob 0.5 would bridge.
    xs = [0.0, 0.01, 0.02, 1.0, 1.01, 1.02, 1.03, 1.04, 2.0, 2.01, 2.02, 0.5]
    xyz = np.column_stack([xs, np.zeros(12), np.zeros(12)])
    probs = np.array([0.9] * 11 + [0.5])
    ids = cluster_cracks(xyz, probs, DetectionParams(threshold=0.59, radius=0.015, min_points=3))
    assert ids.dtype == np.int32
    # Largest first; the tie between the two size-3 groups goes to the smaller x.
    assert ids.tolist() == [2, 2, 2, 1, 1, 1, 1, 1, 3, 3, 3, 0]
    ids = cluster_cracks(xyz, probs, DetectionParams(threshold=0.59, radius=0.015, min_points=4))
    assert ids.tolist() == [0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 0, 0]
    # Threshold is inclusive: prob exactly 0.59 is a crack point.
    one = cluster_cracks(np.zeros((1, 3)), np.array([0.59]), DetectionParams(0.59, 0.04, 1))
    assert one.tolist() == [1]
    assert cluster_cracks(xyz, np.zeros(12), DetectionParams(0.59, 0.04, 1)).tolist() == [0] * 12


def test_cluster_cracks_min_mean_prob_drops_faint_clusters_then_renumbers():
    xs = [0.0, 0.01, 0.02, 1.0, 1.01, 1.02, 1.03, 2.0, 2.01]
    xyz = np.column_stack([xs, np.zeros(9), np.zeros(9)])
    # means (exact in binary): group 0 -> 0.75, group 1 -> 0.625, group 2 -> 0.875
    probs = np.array([0.75, 0.75, 0.75, 0.5, 0.5, 0.75, 0.75, 0.875, 0.875])
    assert cluster_cracks(xyz, probs, DetectionParams(0.5, 0.015, 1)).tolist() == [
        2,
        2,
        2,
        1,
        1,
        1,
        1,
        3,
        3,
    ]
    # exactly at the mean is kept; below it dropped; the survivors are renumbered by size
    at = DetectionParams(0.5, 0.015, 1, min_mean_prob=0.625)
    assert cluster_cracks(xyz, probs, at).tolist() == [2, 2, 2, 1, 1, 1, 1, 3, 3]
    above = DetectionParams(0.5, 0.015, 1, min_mean_prob=0.63)
    assert cluster_cracks(xyz, probs, above).tolist() == [1, 1, 1, 0, 0, 0, 0, 2, 2]
    assert (
        cluster_cracks(xyz, probs, DetectionParams(0.5, 0.015, 1, min_mean_prob=0.9)).tolist()
        == [0] * 9
    )


def test_cluster_cracks_ids_do_not_depend_on_point_order():
    rng = np.random.default_rng(3)
    blobs = [
        rng.normal(c, 0.01, (n, 3)) for c, n in (((0, 0, 0), 30), ((1, 0, 0), 30), ((2, 0, 0), 50))
    ]
    xyz = np.vstack(blobs)
    probs = rng.uniform(0.6, 1.0, len(xyz))
    ids = cluster_cracks(xyz, probs, DetectionParams(radius=0.05, min_points=20))
    perm = rng.permutation(len(xyz))
    np.testing.assert_array_equal(
        cluster_cracks(xyz[perm], probs[perm], DetectionParams(radius=0.05)), ids[perm]
    )
    assert np.bincount(ids)[1:].tolist() == [50, 30, 30]


def test_cluster_cracks_bad_input():
    with pytest.raises(BadInputError, match="probs"):
        cluster_cracks(np.zeros((3, 3)), np.zeros(2))
    with pytest.raises(BadInputError, match="NaN"):
        cluster_cracks(np.zeros((2, 3)), np.array([0.9, np.nan]))
    with pytest.raises(ConfigError, match="min_points"):
        cluster_cracks(np.zeros((2, 3)), np.ones(2), DetectionParams(min_points=0))
    with pytest.raises(BadInputError, match="DetectionParams"):
        cluster_cracks(np.zeros((2, 3)), np.ones(2), {"threshold": 0.5})


def grow_reference(xyz: np.ndarray, labels: np.ndarray, radius: float) -> np.ndarray:
    """Seeded growth by scipy's multi-source Dijkstra on the full pairwise graph."""
    dist = squareform(pdist(xyz))
    graph = np.where(dist <= radius, dist, 0.0)
    # Growth never steps into a seed's label from outside it, but paths may run through seeds.
    seeds = np.flatnonzero(labels >= 0)
    if seeds.size == 0:
        return labels.copy()
    _, _, sources = dijkstra(
        csr_matrix(graph), indices=seeds, min_only=True, return_predecessors=True
    )
    out = np.where(sources >= 0, labels[np.maximum(sources, 0)], -1)
    out[seeds] = labels[seeds]
    return out


def test_grow_clusters_splits_a_bridge_at_its_middle_and_drops_the_unreached():
    # Seeds A (label 0) at x = 0 and B (label 1) at x = 1; a bridge of points 0.1 apart between
    # them; a separate chain at y = 5 that no seed reaches.
    bridge = np.arange(1, 10) * 0.1
    xyz = np.zeros((14, 3))
    xyz[1:10, 0] = bridge
    xyz[10, 0] = 1.0
    xyz[11:14] = [[0, 5, 0], [0.1, 5, 0], [0.2, 5, 0]]
    labels = np.array([0] + [-1] * 9 + [1] + [-1] * 3)
    out = grow_clusters(xyz, labels, 0.1000001)
    # x = 0.1 .. 0.4 are nearer A; 0.6 .. 0.9 nearer B; 0.5 is equidistant: the smaller label.
    assert out.tolist() == [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, -1, -1, -1]
    # Steps are inclusive at the radius, and a radius too short reaches nothing.
    assert grow_clusters(xyz[:3], np.array([0, -1, -1]), 0.1).tolist() == [0, 0, 0]
    assert grow_clusters(xyz[:3], np.array([0, -1, -1]), 0.099).tolist() == [0, -1, -1]


def test_grow_clusters_paths_pass_through_seeds_of_other_labels():
    # A - b - B - c on a line: c is nearer to seed B; b is nearer to A (0.1 against 0.15).
    xyz = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.25, 0, 0], [0.3, 0, 0]])
    out = grow_clusters(xyz, np.array([0, -1, 1, -1]), 0.16)
    assert out.tolist() == [0, 0, 1, 1]


@pytest.mark.parametrize("seed", range(5))
def test_grow_clusters_matches_shortest_path_reference(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(30, 300))
    xyz = rng.uniform(0, 1, (n, 3)) * rng.uniform(0.3, 2, 3)
    radius = float(rng.uniform(0.1, 0.4))
    labels = np.full(n, -1)
    seeds = rng.choice(n, int(rng.integers(1, 8)), replace=False)
    labels[seeds] = rng.integers(0, 4, seeds.size)
    out = grow_clusters(xyz, labels, radius)
    np.testing.assert_array_equal(out, grow_reference(xyz, labels, radius))
    perm = rng.permutation(n)
    np.testing.assert_array_equal(grow_clusters(xyz[perm], labels[perm], radius), out[perm])


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_grow_clusters_in_groups_of_components_matches_the_reference(threads):
    # Blobs far apart: some with seeds of several labels (grown, in groups), one with seeds of
    # one label (taken whole), one with none (left -1).
    rng = np.random.default_rng(11)
    blobs = [rng.uniform(0, 1, (int(rng.integers(20, 200)), 3)) + [5.0 * k, 0, 0] for k in range(7)]
    xyz = np.vstack(blobs)
    labels = np.full(len(xyz), -1)
    start = np.cumsum([0] + [len(b) for b in blobs])
    for k in range(6):
        at = rng.choice(np.arange(start[k], start[k + 1]), 4, replace=False)
        labels[at] = [k, k, k + 1, k + 2] if k < 5 else [9, 9, 9, 9]
    out = grow_clusters(xyz, labels, 0.3, threads=threads)
    np.testing.assert_array_equal(out, grow_reference(xyz, labels, 0.3))
    assert (out[start[6] :] == -1).all() and (out[start[5] : start[6]] == 9).all()


def test_euclidean_clusters_on_a_lattice_at_the_radius():
    # Lattice points exactly the radius apart link (inclusive; the coordinates are exact in
    # binary); on the checkerboard half of the lattice no two are that close.
    step = 0.25
    ijk = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3)
    xyz = ijk * step + [1024.0, 2048.0, 64.0]
    assert euclidean_clusters(xyz, step).tolist() == [0] * len(xyz)
    even = ijk.sum(axis=1) % 2 == 0
    assert euclidean_clusters(xyz[even], step).tolist() == list(range(even.sum()))
    assert euclidean_clusters(xyz[even], step * np.sqrt(2)).tolist() == [0] * even.sum()
    some = even | (ijk[:, 0] == 0)
    assert same_partition(euclidean_clusters(xyz[some], step), brute_force(xyz[some], step))


def test_single_linkage_and_growth_where_fine_cells_would_not_be_exact():
    # A nanometre radius over ten kilometres: fine cells' indices near 2**53, where two points
    # farther apart than the radius could share one; and a grid the fine cells would make too
    # large. Both fall back to cells of the radius, each pair looked at.
    x = 10927985.459886253
    xyz = np.array([[0.0, 0, 0], [x, 0, 0], [np.nextafter(x, np.inf), 0, 0]])
    assert euclidean_clusters(xyz, 1.012550211473198e-09).tolist() == [0, 1, 2]
    assert grow_clusters(xyz, np.array([-1, 0, -1]), 1.0125e-09).tolist() == [-1, 0, -1]
    wide = np.array([[0.0, 0, 0], [1000, 1000, 100], [1000, 1000, 100.0002]])
    assert euclidean_clusters(wide, 3e-4).tolist() == [0, 1, 1]
    assert grow_clusters(wide, np.array([0, -1, 1]), 3e-4).tolist() == [0, 1, 1]


def test_grow_clusters_trivial_and_bad_input():
    assert grow_clusters(np.zeros((0, 3)), np.zeros(0, int), 0.1).tolist() == []
    assert grow_clusters(np.zeros((2, 3)), np.array([-1, -1]), 0.1).tolist() == [-1, -1]
    assert grow_clusters(np.zeros((2, 3)), np.array([3, 2]), 0.1).tolist() == [3, 2]
    with pytest.raises(BadInputError, match="labels"):
        grow_clusters(np.zeros((2, 3)), np.array([0, -2]), 0.1)
    with pytest.raises(BadInputError, match="labels"):
        grow_clusters(np.zeros((2, 3)), np.array([0]), 0.1)
    with pytest.raises(BadInputError, match="radius"):
        grow_clusters(np.zeros((2, 3)), np.array([0, -1]), 0.0)


def test_cluster_cracks_seeds_keep_two_cracks_apart_that_a_faint_bridge_joins():
    # Points h = 1/128 m apart on a line (exact in binary, so path lengths tie exactly): two
    # cracks of 5 points (prob 0.9) at 0..4h and 10h..14h, joined by a bridge of faint crack
    # points (prob 0.6) at 5h..9h; a faint group alone far away.
    h = 1 / 128
    xs = np.r_[np.arange(15), 100, 101, 102] * h
    xyz = np.column_stack([xs, np.zeros(18), np.zeros(18)])
    probs = np.r_[[0.9] * 5, [0.6] * 5, [0.9] * 5, [0.6] * 3]
    r = 1.01 * h
    plain = cluster_cracks(xyz, probs, DetectionParams(threshold=0.5, radius=r, min_points=1))
    assert plain.tolist() == [1] * 15 + [2] * 3
    seeded = cluster_cracks(xyz, probs, DetectionParams(0.5, r, 1, seed_threshold=0.8))
    # The bridge is shared by distance (7h is equidistant: the crack with the smaller point, at
    # x = 0, takes it); the faint group alone has no seed and is dropped.
    assert seeded.tolist() == [1] * 8 + [2] * 7 + [0] * 3
    # Δ_S 0 is single linkage, and one at or below Δ_H is refused; Δ_n and Δ_p apply to the
    # grown clusters.
    with pytest.raises(ConfigError, match="seed_threshold"):
        DetectionParams(0.5, r, 1, seed_threshold=0.5)
    assert (
        cluster_cracks(xyz, probs, DetectionParams(0.5, r, 1, seed_threshold=0.0)).tolist()
        == plain.tolist()
    )
    assert cluster_cracks(xyz, probs, DetectionParams(0.5, r, 8, seed_threshold=0.8)).tolist() == (
        [1] * 8 + [0] * 10
    )
    # means: first crack (5 * 0.9 + 3 * 0.6) / 8 = 0.7875, second (2 * 0.6 + 5 * 0.9) / 7 ≈ 0.814
    assert cluster_cracks(
        xyz, probs, DetectionParams(0.5, r, 1, 0.8, seed_threshold=0.8)
    ).tolist() == ([0] * 8 + [1] * 7 + [0] * 3)
    assert (
        cluster_cracks(xyz, probs, DetectionParams(0.5, r, 1, seed_threshold=0.95)).tolist()
        == [0] * 18
    )
    with pytest.raises(ConfigError, match="seed_threshold"):
        cluster_cracks(xyz, probs, DetectionParams(0.5, seed_threshold=float("nan")))


def test_cluster_cracks_seeded_ids_do_not_depend_on_point_order():
    rng = np.random.default_rng(5)
    xyz = rng.uniform(0, 1, (600, 3)) * [1.0, 1.0, 0.05]
    probs = rng.uniform(0.3, 1.0, 600)
    ids = cluster_cracks(xyz, probs, DetectionParams(0.5, 0.06, 3, seed_threshold=0.9))
    assert ids.max() > 1
    perm = rng.permutation(600)
    np.testing.assert_array_equal(
        cluster_cracks(xyz[perm], probs[perm], DetectionParams(0.5, 0.06, 3, seed_threshold=0.9)),
        ids[perm],
    )


def _trace(start, direction, length: float, step: float = 0.005) -> np.ndarray:
    """A row of points ``step`` apart from ``start`` along ``direction`` (a thin crack)."""
    direction = np.asarray(direction, dtype=np.float64)
    direction /= np.linalg.norm(direction)
    t = np.arange(0.0, length + 1e-9, step)
    return np.asarray(start, dtype=np.float64) + t[:, None] * direction


def _crossing() -> tuple[np.ndarray, np.ndarray]:
    """Crack 1, 0.6 m along x, crossed at its middle by crack 2, 0.3 m along y."""
    one = _trace([-0.3, 0.0, 0.0], [1, 0, 0], 0.6)
    two = _trace([0.0025, -0.15, 0.0], [0, 1, 0], 0.3)
    return np.vstack([one, two]), np.r_[np.ones(len(one), int), np.full(len(two), 2)]


def test_split_traces_separates_crossing_cracks():
    xyz, truth = _crossing()
    probs = np.ones(len(xyz))
    whole = cluster_cracks(xyz, probs, DetectionParams(0.5, 0.02, 5))
    assert np.unique(whole).tolist() == [1]  # one cluster for both cracks
    ids = cluster_cracks(xyz, probs, DetectionParams(0.5, 0.02, 5, split_angle=30.0))
    # Away from the crossing (where either crack may take a point) each crack is one id,
    # the two halves of crack 1 joined again across crack 2.
    far = np.linalg.norm(xyz[:, :2], axis=1) > 0.05
    assert np.unique(ids[far & (truth == 1)]).tolist() == [1]  # the longer crack first
    assert np.unique(ids[far & (truth == 2)]).tolist() == [2]
    assert np.unique(ids).tolist() == [1, 2]
    np.testing.assert_array_equal(split_traces(xyz, whole, 30.0, 5), ids)


def test_split_traces_keeps_a_tee_whole_a_branch_stays_with_its_crack():
    one = _trace([-0.3, 0.0, 0.0], [1, 0, 0], 0.6)
    two = _trace([0.0, 0.005, 0.0], [0, 1, 0], 0.3)  # ends on crack 1: a branch of it
    xyz = np.vstack([one, two])
    ids = cluster_cracks(xyz, np.ones(len(xyz)), DetectionParams(0.5, 0.02, 5, split_angle=30.0))
    assert np.unique(ids).tolist() == [1]


def test_split_traces_keeps_single_cracks_whole():
    rng = np.random.default_rng(3)
    straight = _trace([0.0, 0.0, 0.0], [1, 1, 0], 0.8)
    angle = np.linspace(0.0, np.pi / 2, 200)  # a quarter circle of radius 0.4 m, 3 mm apart
    arc = np.stack([2 + 0.4 * np.cos(angle), 0.4 * np.sin(angle), np.zeros_like(angle)], axis=1)
    g = np.arange(0.0, 0.3, 0.004)  # a wide crack: a band 6 cm across, not linear at Δ_r
    band = np.stack(np.meshgrid(g, np.arange(0.0, 0.06, 0.004)), -1).reshape(-1, 2)
    band = np.c_[band + [5.0, 0.0], np.zeros(len(band))]
    for xyz in (straight, arc, band):
        xyz = xyz + rng.normal(0, 0.0005, xyz.shape)
        ids = cluster_cracks(
            xyz, np.ones(len(xyz)), DetectionParams(0.5, 0.02, 5, split_angle=30.0)
        )
        assert np.unique(ids).tolist() == [1]


def test_split_traces_is_independent_of_point_order():
    xyz, _ = _crossing()
    extra = _trace([1.0, 1.0, 0.0], [1, 0.3, 0], 0.2)  # a separate crack
    xyz = np.vstack([xyz, extra]) + np.random.default_rng(5).normal(
        0, 0.0005, (len(xyz) + len(extra), 3)
    )
    probs = np.ones(len(xyz))
    ids = cluster_cracks(xyz, probs, DetectionParams(0.5, 0.02, 5, split_angle=30.0))
    assert ids.max() == 3
    perm = np.random.default_rng(6).permutation(len(xyz))
    np.testing.assert_array_equal(
        cluster_cracks(xyz[perm], probs[perm], DetectionParams(0.5, 0.02, 5, split_angle=30.0)),
        ids[perm],
    )


def test_split_traces_off_and_bad_angles():
    xyz, _ = _crossing()
    probs = np.ones(len(xyz))
    np.testing.assert_array_equal(
        cluster_cracks(xyz, probs, DetectionParams(0.5, 0.02, 5, split_angle=0.0)),
        cluster_cracks(xyz, probs, DetectionParams(0.5, 0.02, 5)),
    )
    for bad in (-1.0, 90.0, float("nan")):
        with pytest.raises(ConfigError, match="split_angle"):
            cluster_cracks(xyz, probs, DetectionParams(0.5, 0.02, 5, split_angle=bad))
    with pytest.raises(BadInputError, match="split_angle"):
        split_traces(xyz, np.ones(len(xyz)), 0.0)
    assert not split_traces(xyz, np.zeros(len(xyz))).any()


@pytest.mark.parametrize("seed", range(4))
def test_clusters_rank_by_their_smallest_point_as_a_full_lexsort_does(seed):
    from pointcrack3d.linkage import _lex_first

    rng = np.random.default_rng(seed)
    m, n = int(rng.integers(1, 600)), int(rng.integers(1, 30))
    xyz = np.round(rng.random((m, 3)) * 3, seed % 2)  # many equal coordinates and points
    labels = rng.integers(0, n, m)
    lex = np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))  # slow and obvious: every point
    first = np.full(n, m)
    np.minimum.at(first, labels[lex], np.arange(m))
    rank = _lex_first(xyz, labels, n)
    some = first < m
    np.testing.assert_array_equal(np.argsort(rank[some]), np.argsort(first[some]))
    assert (rank[~some] == n).all() and sorted(rank[some]) == list(range(some.sum()))


@pytest.mark.parametrize("seed", range(3))
def test_cells_of_the_radius_give_the_same_partition(seed, monkeypatch):
    from pointcrack3d import linkage

    rng = np.random.default_rng(seed)
    xyz = rng.uniform(0, 1, (int(rng.integers(50, 400)), 3)) * rng.uniform(0.2, 2, 3)
    radius = float(rng.uniform(0.03, 0.3))
    fine = euclidean_clusters(xyz, radius)
    monkeypatch.setattr(linkage, "_FINE_CELLS", 0.0)  # every cloud in cells of the radius
    np.testing.assert_array_equal(euclidean_clusters(xyz, radius), fine)
    assert same_partition(fine, brute_force(xyz, radius))
