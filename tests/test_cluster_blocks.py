"""Clustering block by block, a batch of whole components at a time, equals clustering at once."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointcrack3d.cluster import cluster_cracks
from pointcrack3d.cluster_blocks import CandidateStore
from pointcrack3d.config import DetectionParams


def _by_blocks(tmp_path, xyz, prob, params, side, budget, origin=(0.0, 0.0, 0.0)):
    """The candidates of ``xyz`` cut into boxes of ``side`` and clustered through the store;
    crack ids per point (0 elsewhere)."""
    cand = np.flatnonzero(prob >= params.threshold)
    origin = np.asarray(origin, dtype=np.float64)
    block = np.floor((xyz[cand] - origin) / side).astype(np.int64)
    keys, inv = np.unique(block, axis=0, return_inverse=True)
    store = CandidateStore(tmp_path, params)
    for k in np.random.default_rng(0).permutation(len(keys)):  # blocks in any order
        rows = cand[inv.ravel() == k]
        lo = origin + keys[k] * side
        store.add(rows, xyz[rows], prob[rows], lo, lo + side)
    index, cxyz, cprob, ids = store.cluster(budget)
    np.testing.assert_array_equal(cxyz, xyz[index])
    np.testing.assert_array_equal(cprob, prob[index])
    assert (np.diff(index) > 0).all() and (ids > 0).all()
    out = np.zeros(len(xyz), np.int32)
    out[index] = ids
    return out


def _whole(xyz, prob, params):
    out = np.zeros(len(xyz), np.int32)
    cand = np.flatnonzero(prob >= params.threshold)
    out[cand] = cluster_cracks(xyz[cand], prob[cand], params)
    return out


def _cracks(rng, n_cracks=6, n=3000):
    """Curved strips of crack points, one per lane 0.4 m wide, with a probability falling off
    from their middle and a gap in each, among scattered surface points."""
    parts, probs = [], []
    for k in range(n_cracks):
        t = np.sort(rng.uniform(0, 1, n // n_cracks))
        t = t[(t < 0.45) | (t > 0.5)]  # a gap of about 6 cm
        heading = rng.uniform(-0.3, 0.3) + rng.uniform(-0.5, 0.5) * t
        uv = np.column_stack([1.2 * t, 0.4 * k + 0.1 + np.cumsum(np.sin(heading)) * 1.2 / len(t)])
        off = rng.normal(0, 0.01, len(t))
        parts.append(np.column_stack([uv[:, 0], uv[:, 1] + off, rng.normal(0, 0.003, len(t))]))
        probs.append(np.clip(0.9 - 20 * np.abs(off) + rng.normal(0, 0.1, len(t)), 0, 1))
    noise = np.column_stack([rng.uniform(-0.2, 1.4, (n, 1)), rng.uniform(0, 0.4 * n_cracks, (n, 1)),
                             rng.normal(0, 0.003, (n, 1))])  # fmt: skip
    parts.append(noise)
    probs.append(rng.uniform(0, 0.75, n))
    return np.vstack(parts), np.concatenate(probs).astype(np.float32)


PARAMS = {
    "seeded, gaps joined, Δ_p": DetectionParams(0.5, 0.04, 10, 0.55, 0.6, 0.0, 0.2, 30.0),
    "seeded": DetectionParams(0.5, 0.03, 5, 0.0, 0.65),
    "single linkage, gaps joined": DetectionParams(0.5, 0.04, 5, 0.0, 0.0, 0.0, 0.15, 45.0),
    "single linkage": DetectionParams(0.45, 0.02, 3),
    "seeded, traces split": DetectionParams(0.5, 0.04, 10, 0.56, 0.58, 30.0),
}


@pytest.mark.parametrize("name", list(PARAMS))
@pytest.mark.parametrize("side,budget", [(0.25, 50), (0.7, 10**9), (5.0, 1)])
def test_blocks_equal_whole_scan(tmp_path, name, side, budget):
    xyz, prob = _cracks(np.random.default_rng(3))
    params = PARAMS[name]
    want = _whole(xyz, prob, params)
    assert want.max() >= 3
    np.testing.assert_array_equal(_by_blocks(tmp_path, xyz, prob, params, side, budget), want)


def test_a_crack_through_a_block_corner_is_one_crack(tmp_path):
    t = np.linspace(-0.5, 0.5, 400)
    xyz = np.column_stack([t, t, np.zeros_like(t)])  # through the corner (0, 0) of four blocks
    prob = np.full(len(t), 0.9, np.float32)
    params = DetectionParams(0.5, 0.01, 5, 0.0, 0.6)
    ids = _by_blocks(tmp_path, xyz, prob, params, 0.5, 10, origin=(-1.0, -1.0, -0.25))
    np.testing.assert_array_equal(ids, np.ones(len(t), np.int32))


def test_components_without_seeds_and_empty_stores(tmp_path):
    params = DetectionParams(0.5, 0.05, 1, 0.0, 0.95)
    xyz = np.array([[0.0, 0, 0], [0.03, 0, 0], [1.0, 0, 0], [1.04, 0, 0]])
    prob = np.array([0.6, 0.97, 0.6, 0.7], np.float32)  # only the first pair holds a seed
    np.testing.assert_array_equal(_by_blocks(tmp_path / "a", xyz, prob, params, 0.5, 1),
                                  [1, 1, 0, 0])  # fmt: skip
    index, _, _, ids = CandidateStore(tmp_path / "b", params).cluster(10)
    assert index.size == ids.size == 0


def test_trace_splitting_with_gap_joining(tmp_path):
    xyz, prob = _cracks(np.random.default_rng(5), n_cracks=3, n=1500)
    params = DetectionParams(0.5, 0.04, 5, 0.0, 0.6, 45.0, 0.2, 30.0)
    np.testing.assert_array_equal(
        _by_blocks(tmp_path, xyz, prob, params, 0.3, 100), _whole(xyz, prob, params)
    )


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    side=st.floats(0.05, 2.0),
    budget=st.integers(1, 3000),
    radius=st.sampled_from([0.01, 0.03, 0.06]),
    join=st.sampled_from([0.0, 0.1, 0.3]),
)
def test_blocks_equal_whole_scan_property(tmp_path_factory, seed, side, budget, radius, join):
    rng = np.random.default_rng(seed)
    xyz, prob = _cracks(rng, n_cracks=int(rng.integers(1, 5)), n=800)
    params = DetectionParams(0.5, radius, 3, 0.0, 0.6, 0.0, join, 30.0)
    got = _by_blocks(tmp_path_factory.mktemp("s"), xyz, prob, params, side, budget)
    np.testing.assert_array_equal(got, _whole(xyz, prob, params))
