"""The lowest and highest corner of a set of points, in one compiled pass.

numpy reduces an (N, 3) array along its first axis several times slower than it reads it
(0.2 s for each of ``min(axis=0)`` and ``max(axis=0)`` on 10 M points); the pipeline takes the
corners of whole scans at several stages.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["bounds"]


def bounds(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(xyz.min(axis=0), xyz.max(axis=0))`` of (N, d) points, N >= 1, as float64.

    The same numbers as numpy's (a column holding NaN gives NaN).

    Raises:
        ValueError: ``xyz`` is not 2-D or has no rows (as numpy's reductions do).
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[0] == 0:
        raise ValueError(f"bounds needs (N, d) points with N >= 1, got shape {xyz.shape}")
    return _bounds(np.ascontiguousarray(xyz, dtype=np.float64))


@numba.njit(cache=True, nogil=True)
def _bounds(xyz):  # pragma: no cover - compiled
    lo = np.empty(xyz.shape[1])
    hi = np.empty(xyz.shape[1])
    for a in range(xyz.shape[1]):  # a column at a time: one running pair in registers
        low = high = xyz[0, a]
        for i in range(1, xyz.shape[0]):
            v = xyz[i, a]
            if v < low or v != v:  # NaN sticks: no comparison with it is true
                low = v
            if v > high or v != v:
                high = v
        lo[a], hi[a] = low, high
    return lo, hi
