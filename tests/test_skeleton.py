"""Tests of the skeleton's graph and shortest paths against slow, obvious references."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial.distance import cdist

from pointcrack3d.skeleton import _centres, _Mask, _pixel_graph, _Sweep


def _random_mask(seed: int, width: int = 23, share: float = 0.55) -> _Mask:
    """Open pixels of a random field (several components), keys row * width + column."""
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(rng.random((17, width - 3)) < share)
    keys = np.sort((rows + 1) * width + cols + 1)
    h = 0.01
    return _Mask(keys, _centres(keys, width, h), width, h, np.zeros(2))


def _reference_graph(mask: _Mask) -> np.ndarray:
    """Dense weights: 8-neighbours by their length, then per other component one bridge to
    the largest from its pixel nearest to it (the first of equals), both ways."""
    ij = np.column_stack([mask.keys // mask.width, mask.keys % mask.width])
    step = np.abs(ij[:, None] - ij[None])
    near = step.max(axis=2) == 1
    w = np.where(near, mask.h * np.sqrt(step.sum(axis=2).clip(1, 2)), 0.0)
    n_comp, comp = connected_components(w, directed=False)
    assert n_comp > 1  # the case has bridges to make
    main = np.argmax(np.bincount(comp))
    in_main = np.flatnonzero(comp == main)
    for c in range(n_comp):
        if c == main:
            continue
        mine = np.flatnonzero(comp == c)
        d = cdist(mask.xy[mine], mask.xy[in_main])
        best = d.min(axis=1)
        i = int(np.flatnonzero(best == best.min())[0])
        j = in_main[int(np.argmin(d[i]))]
        w[mine[i], j] = w[j, mine[i]] = best[i]
    return w


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 7])
def test_pixel_graph_equals_a_dense_reference(seed):
    mask = _random_mask(seed)
    graph = _pixel_graph(mask)
    ref = _reference_graph(mask)
    got = graph.toarray()
    # The bridge's main-side pixel may be any of equally near ones: compare the lengths of
    # bridges and the 8-neighbour edges exactly.
    one_step = ref <= mask.h * math.sqrt(2) * (1 + 1e-12)
    np.testing.assert_array_equal(np.where(one_step, got, 0), np.where(one_step, ref, 0))
    assert np.array_equal(np.sort(got[~one_step & (got > 0)]), np.sort(ref[~one_step & (ref > 0)]))
    assert connected_components(graph, directed=False)[0] == 1
    assert (graph != graph.T).nnz == 0
    assert np.all(np.diff(graph.indptr) >= 0) and graph.has_sorted_indices


@pytest.mark.parametrize("seed", range(6))
def test_sweep_adding_sources_equals_a_multi_source_dijkstra(seed):
    rng = np.random.default_rng(100 + seed)
    mask = _random_mask(seed, share=0.8)
    graph = _pixel_graph(mask)
    graph.data = graph.data * rng.uniform(0.5, 2.0, graph.data.size)
    graph = (graph + graph.T) * 0.5  # still symmetric, uneven weights
    m = graph.shape[0]
    batches = [rng.choice(m, size=k, replace=False) for k in (1, 3, 2)]
    sweep = _Sweep(graph)
    for k in range(len(batches)):
        sweep.add(batches[k])
        sources = np.unique(np.concatenate(batches[: k + 1]))
        ref = dijkstra(graph, directed=True, indices=sources, min_only=True)
        np.testing.assert_allclose(sweep.dist, ref, rtol=1e-12, atol=1e-15)
        # Each predecessor is a neighbour on a shortest path; the sources have none.
        v = np.flatnonzero(sweep.pred >= 0)
        u = sweep.pred[v]
        step = np.asarray(graph[u, v]).ravel()
        assert np.all(step > 0)
        np.testing.assert_allclose(sweep.dist[u] + step, sweep.dist[v], rtol=1e-12)
        assert set(np.flatnonzero(sweep.pred < 0)) == set(sources)
    sweep.restart([0])
    np.testing.assert_allclose(sweep.dist, dijkstra(graph, indices=0), rtol=1e-12)


def _dp_reference(path: np.ndarray, tol: float) -> list[int]:
    """Douglas-Peucker by recursion, the obvious way: indices kept."""

    def seg_dist(p, a, b):
        d = b - a
        t = 0.0 if not d.any() else float(np.clip((p - a) @ d / (d @ d), 0, 1))
        return float(np.linalg.norm(p - a - t * d))

    def rec(i, j):
        if j - i < 2:
            return []
        dists = [seg_dist(path[k], path[i], path[j]) for k in range(i + 1, j)]
        k = int(np.argmax(dists)) + i + 1
        if dists[k - i - 1] <= tol:
            return []
        return rec(i, k) + [k] + rec(k, j)

    return [0, *rec(0, len(path) - 1), len(path) - 1] if len(path) > 1 else list(range(len(path)))


def test_simplify_keeps_the_corners_of_a_polyline():
    from pointcrack3d.skeleton import simplify

    line = np.column_stack([np.linspace(0, 1, 101), np.zeros(101)])
    np.testing.assert_array_equal(simplify(line, 1e-6), line[[0, -1]])
    ell = np.vstack([line, np.column_stack([np.ones(50), np.linspace(0.02, 1, 50)])])
    np.testing.assert_array_equal(simplify(ell, 1e-3), ell[[0, 100, -1]])
    assert simplify(ell[:1], 0.1).shape == (1, 2) and simplify(ell[:0], 0.1).shape == (0, 2)


@pytest.mark.parametrize("seed", range(5))
def test_simplify_equals_a_recursive_reference(seed):
    from pointcrack3d.skeleton import simplify

    rng = np.random.default_rng(seed)
    path = np.cumsum(rng.normal(0, 0.01, (rng.integers(2, 300), 2)), axis=0)
    for tol in (0.0, 0.003, 0.01, 0.05):
        kept = simplify(path, tol)
        np.testing.assert_array_equal(kept, path[_dp_reference(path, tol)])


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("max_raster", [0, None])
def test_open_mask_equals_every_pixel_checked(seed, max_raster):
    from pointcrack3d.skeleton import MAX_RASTER, _open_mask

    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.03, 0.05, (60, 2)) * [1.0, 0.4]
    h, rho = 0.004, 0.0075 + 0.002 * seed
    mask, _ = _open_mask(q, h, rho, MAX_RASTER if max_raster is None else max_raster)
    lo = np.round(mask.shift / h).astype(int)
    got = np.column_stack([mask.keys // mask.width, mask.keys % mask.width]) + lo
    # Every pixel of a box around the points, open where its centre is nearer than rho.
    i, j = np.meshgrid(np.arange(-20, 20), np.arange(-20, 20), indexing="ij")
    ij = np.column_stack([i.ravel(), j.ravel()])
    near = cdist((ij + 0.5) * h, q).min(axis=1) < rho * (1 + 1e-9)
    edge = near.reshape(i.shape)
    assert near.sum() > 50 and not (edge[[0, -1]].any() or edge[:, [0, -1]].any())
    np.testing.assert_array_equal(got, ij[near])  # both in row-major order
    np.testing.assert_array_equal(mask.xy, _centres(mask.keys, mask.width, h))
