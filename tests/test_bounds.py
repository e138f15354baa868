"""The corners of a point set: numpy's min and max along the first axis, the same numbers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pointcrack3d.bounds import bounds


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    arrays(
        np.float64,
        st.tuples(st.integers(1, 40), st.integers(1, 4)),
        elements=st.floats(allow_nan=True, allow_infinity=True, width=64),
    )
)
def test_bounds_are_numpy_s_min_and_max(xyz):
    lo, hi = bounds(xyz)
    np.testing.assert_array_equal(lo, xyz.min(axis=0))
    np.testing.assert_array_equal(hi, xyz.max(axis=0))


def test_bounds_of_a_hand_made_set():
    xyz = np.array([[1.0, -2.0, 3.0], [0.5, 4.0, 3.0], [2.0, 0.0, np.nan]])
    lo, hi = bounds(xyz)
    np.testing.assert_array_equal(lo, [0.5, -2.0, np.nan])
    np.testing.assert_array_equal(hi, [2.0, 4.0, np.nan])
    lo, hi = bounds(np.array([[7, 8, 9]], dtype=np.int32))  # any numbers, as float64
    assert lo.dtype == np.float64 and lo.tolist() == hi.tolist() == [7.0, 8.0, 9.0]


@pytest.mark.parametrize("shape", [(0, 3), (3,), (2, 3, 1)])
def test_bounds_refuse_what_has_no_corners(shape):
    with pytest.raises(ValueError, match="bounds needs"):
        bounds(np.zeros(shape))
