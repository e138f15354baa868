"""Tile probabilities back onto every point: tile-then-merge is the identity (paper §III-C)."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.config import TileConfig
from pointcrack3d.errors import BadInputError, PointCrackError
from pointcrack3d.merge import ProbabilityMerger, merge_tile_probs
from pointcrack3d.tiling import Tile, iter_tiles


def _tile(members, sample, owner):
    return Tile(
        origin=np.zeros(3),
        sample=np.asarray(sample, np.int64),
        members=np.asarray(members, np.int64),
        owner=np.asarray(owner, np.int64),
        n_real=len(set(sample)),
    )


def test_overlap_is_averaged_by_hand():
    a = _tile([0, 1, 2], [0, 2], [0, 0, 1])  # point 1 is owned by sample 0 (point 0)
    b = _tile([1, 2, 3], [1, 3], [0, 0, 1])
    merger = ProbabilityMerger(4)
    merger.add(a, np.array([0.2, 0.8]))
    merger.add(b, np.array([0.6, 1.0]))
    np.testing.assert_allclose(merger.result(), [0.2, 0.4, 0.7, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(merger.counts, [1, 2, 2, 1])
    assert merger.result().dtype == np.float32


def test_uncovered_points_are_an_error_naming_the_count():
    merger = ProbabilityMerger(5)
    merger.add(_tile([0, 1, 2], [0], [0, 0, 0]), np.array([0.5]))
    with pytest.raises(PointCrackError, match="2 of 5 points"):
        merger.result()


def test_add_rejects_mismatched_probabilities():
    merger = ProbabilityMerger(3)
    with pytest.raises(BadInputError, match="2 samples but got 3"):
        merger.add(_tile([0, 1], [0, 1], [0, 1]), np.zeros(3))
    with pytest.raises(BadInputError, match="outside"):
        merger.add(_tile([0, 7], [0, 7], [0, 1]), np.zeros(2))
    with pytest.raises(BadInputError, match="differ in number"):
        merge_tile_probs(3, [_tile([0, 1, 2], [0], [0, 0, 0])], [])


@pytest.mark.parametrize("stride", [0.5, 0.25, 0.2])
def test_tile_then_merge_is_the_identity(stride):
    # with n at least the largest tile, every point is its own sample: merge returns the input
    gen = np.random.default_rng(20)
    xyz = gen.uniform(0, 1.5, (3000, 3))
    values = gen.uniform(0, 1, len(xyz))
    config = TileConfig(size=0.5, n_points=512, stride=stride)
    tiles = list(iter_tiles(xyz, config, rng=0))
    assert max(t.members.size for t in tiles) <= 512
    out = merge_tile_probs(len(xyz), tiles, [values[t.sample] for t in tiles])
    np.testing.assert_allclose(out, values, rtol=1e-6)


@pytest.mark.parametrize("stride", [0.5, 0.25])
def test_merge_matches_slow_reference_with_sampling(stride):
    gen = np.random.default_rng(21)
    xyz = gen.uniform(0, 1.0, (6000, 3))
    config = TileConfig(size=0.5, n_points=64, stride=stride)
    tiles = list(iter_tiles(xyz, config, rng=1))
    probs = [gen.uniform(0, 1, 64) for _ in tiles]
    out = merge_tile_probs(len(xyz), tiles, probs)
    sums = np.zeros(len(xyz))
    counts = np.zeros(len(xyz))
    for t, p in zip(tiles, probs, strict=True):
        for member, own in zip(t.members, t.owner, strict=True):
            sums[member] += p[own]
            counts[member] += 1
    assert (counts > 0).all()
    np.testing.assert_allclose(out, sums / counts, rtol=1e-6)


def test_sample_probability_reaches_the_points_it_stands_for():
    gen = np.random.default_rng(22)
    xyz = gen.uniform(0, 0.5, (5000, 3))
    config = TileConfig(size=0.5, n_points=100, stride=0.5)
    (tile,) = iter_tiles(xyz, config, rng=0)
    probs = np.zeros(100)
    probs[7] = 1.0
    out = merge_tile_probs(len(xyz), [tile], [probs])
    np.testing.assert_array_equal(
        np.flatnonzero(out == 1.0), np.sort(tile.members[tile.owner == 7])
    )
    assert out[tile.sample[7]] == 1.0
