"""Array helpers that numpy has, but holding the GIL.

``np.unique(a, axis=0)`` sorts rows as opaque records and holds the GIL all the
while: on a scan's million vertices, seconds in which the app's window cannot
draw, though the work runs on a worker thread. :func:`unique_rows` gives the
same answer through ``np.lexsort``, which lets other threads run.
"""

from __future__ import annotations

import numpy as np


def unique_rows(a: np.ndarray, return_inverse: bool = False, return_counts: bool = False):
    """The distinct rows of ``a`` in lexicographic order, as ``np.unique(a, axis=0)`` gives them.

    Parameters
    ----------
    a : (N, K) array
    return_inverse : also give, for each row of ``a``, the index of its row in the result
    return_counts : also give how many rows of ``a`` each row of the result stands for

    Returns
    -------
    rows (M, K), then ``inverse`` (N,) and ``counts`` (M,) as asked. (Floats compare by value: 0.0 and -0.0
    are one row.)
    """
    a = np.asarray(a)
    if a.ndim != 2:
        raise ValueError(f"unique_rows needs a 2-D array, got shape {a.shape}")
    n = len(a)
    if n == 0:
        out = [a[:0]]
    else:
        order = np.lexsort(a.T[::-1])  # (lexsort's last key is its first)
        ordered = a[order]
        first = np.empty(n, bool)
        first[0] = True
        np.any(ordered[1:] != ordered[:-1], axis=1, out=first[1:])
        out = [ordered[first]]
    if return_inverse:
        inverse = np.empty(n, np.intp)
        if n:
            inverse[order] = np.cumsum(first) - 1
        out.append(inverse)
    if return_counts:
        out.append(np.diff(np.append(np.flatnonzero(first), n)) if n else np.zeros(0, np.intp))
    return out[0] if len(out) == 1 else tuple(out)
