"""unique_rows gives what np.unique(axis=0) gives (it is there because numpy's holds the GIL)."""

from __future__ import annotations

import numpy as np
import pytest

from shapemask_studio.core.arrays import unique_rows


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.float64, np.float32])
def test_unique_rows_is_numpys_unique_along_rows(dtype, rng):
    a = rng.integers(-3, 4, size=(5000, 3)).astype(dtype)
    if np.issubdtype(dtype, np.floating):
        a = a / 2
    rows, inverse, counts = unique_rows(a, return_inverse=True, return_counts=True)
    want, want_inverse, want_counts = np.unique(a, axis=0, return_inverse=True, return_counts=True)
    np.testing.assert_array_equal(rows, want)
    np.testing.assert_array_equal(inverse, want_inverse.ravel())
    np.testing.assert_array_equal(counts, want_counts)
    np.testing.assert_array_equal(rows[inverse], a)
    np.testing.assert_array_equal(unique_rows(a), want)


def test_unique_rows_of_nothing_and_of_one_column():
    rows, inverse, counts = unique_rows(np.zeros((0, 3)), return_inverse=True, return_counts=True)
    assert rows.shape == (0, 3) and inverse.shape == (0,) and counts.shape == (0,)
    np.testing.assert_array_equal(unique_rows(np.array([[2], [1], [2]])), [[1], [2]])
    np.testing.assert_array_equal(unique_rows(np.array([[0.0, 1.0], [-0.0, 1.0]])), [[0.0, 1.0]])
    with pytest.raises(ValueError, match="2-D"):
        unique_rows(np.arange(4))
