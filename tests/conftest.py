"""Shared fixtures: seeded tiny clouds, and two cracks joined by a faint bridge."""

from __future__ import annotations

import numpy as np
import pytest

from pointcrack3d.cloud import PointCloud


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def tiny_cloud(rng: np.random.Generator) -> PointCloud:
    """200 points with every standard attribute and two extra fields."""
    n = 200
    return PointCloud(
        xyz=rng.uniform(-1, 1, (n, 3)),
        rgb=rng.integers(0, 256, (n, 3), dtype=np.uint8),
        intensity=rng.uniform(0, 1, n).astype(np.float32),
        labels=rng.integers(0, 2, n).astype(np.int32),
        instance=rng.integers(0, 4, n).astype(np.int32),
        fields={
            "normal_x": rng.normal(size=n).astype(np.float32),
            "return_number": rng.integers(1, 4, n).astype(np.uint8),
        },
    )
