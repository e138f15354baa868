"""Tile probabilities back onto every input point (paper §III-C (1)).

Merge is the exact inverse of tiling: a tile carries the original indices of its members and,
for each, the sample that stands for it; every member receives that sample's probability, and
a point covered by several (overlapping) tiles gets the mean over them.
"""

from __future__ import annotations

from collections.abc import Iterable
from itertools import zip_longest

import numpy as np

from pointcrack3d.errors import BadInputError, PointCrackError
from pointcrack3d.tiling import Tile


class ProbabilityMerger:
    """Streaming per-point mean of tile probabilities; memory is O(N), whatever the tile count.

    Args:
        n_points: Number of points N of the cloud the tiles index.
    """

    def __init__(self, n_points: int) -> None:
        if int(n_points) < 0:
            raise BadInputError(None, f"n_points must be >= 0, got {n_points}")
        self.n_points = int(n_points)
        self._sums = np.zeros(self.n_points, np.float64)
        self._counts = np.zeros(self.n_points, np.int32)

    def add(self, tile: Tile, sample_probs: np.ndarray) -> None:
        """Add one tile's (n,) sample probabilities to each of its members."""
        probs = np.asarray(sample_probs, dtype=np.float64).reshape(-1)
        if probs.shape != tile.sample.shape:
            raise BadInputError(
                None, f"tile has {tile.sample.size} samples but got {probs.size} probabilities"
            )
        if tile.members.size and int(tile.members.max()) >= self.n_points:
            raise BadInputError(
                None,
                f"tile member {int(tile.members.max())} is outside a cloud of "
                f"{self.n_points} points",
            )
        # members are distinct within one tile, so fancy-index accumulation is exact
        self._sums[tile.members] += probs[tile.owner]
        self._counts[tile.members] += 1

    @property
    def counts(self) -> np.ndarray:
        """(N,) int32 number of tiles that covered each point so far."""
        return self._counts

    def partial(self) -> np.ndarray:
        """(N,) float32 mean probability over the covering tiles, NaN where none covered."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return (self._sums / self._counts).astype(np.float32)

    def result(self) -> np.ndarray:
        """(N,) float32 mean probability over the covering tiles.

        Raises:
            PointCrackError: Some points were covered by no tile (never silently zero).
        """
        missing = int((self._counts == 0).sum())
        if missing:
            raise PointCrackError(
                f"{missing} of {self.n_points} points were covered by no tile; every point "
                "must lie in a tile (tile with stride <= size and without for_training)"
            )
        return (self._sums / np.maximum(self._counts, 1)).astype(np.float32)


def merge_tile_probs(
    n_points: int, tiles: Iterable[Tile], tile_probs: Iterable[np.ndarray]
) -> np.ndarray:
    """Per-point probabilities from tiles and their (n,) sample probabilities, in step.

    Returns:
        (N,) float32 mean over covering tiles (see :meth:`ProbabilityMerger.result`).
    """
    merger = ProbabilityMerger(n_points)
    done = 0
    for tile, p in zip_longest(tiles, tile_probs):
        if tile is None or p is None:
            raise BadInputError(None, f"tiles and probability arrays differ in number after {done}")
        merger.add(tile, p)
        done += 1
    return merger.result()
