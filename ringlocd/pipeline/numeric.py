"""Two numpy functions the per-ring stages call thousands of times per frame, bit for bit.

Each ring's work is many small array operations, and on arrays of a few hundred elements
``np.median`` and ``np.linalg.norm`` spend most of their time in generic Python (axis handling,
dtype coercion, NaN bookkeeping): about a tenth of a ring's time between them. These do the same
arithmetic in the same order for the cases the pipeline uses, so the poses keep the bits they
had with numpy's functions (``tests/test_stages.py`` checks them against numpy's).
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np

_FAST = (np.dtype(np.float64), np.dtype(np.float32))  # numpy's mean keeps these dtypes


def median(a: np.ndarray) -> np.floating[Any]:
    """``np.median(a)`` over all of a float64 or float32 array, bit for bit: a scalar of its
    dtype, NaN (numpy's own) where ``a`` holds one. Other input goes to numpy itself.

    numpy partitions at the middle and at the end (where the NaNs go) and takes the mean of the
    middle one or two, a sum that starts from +0.0 (so a middle of -0.0 gives +0.0); so does
    this.
    """
    flat = np.ravel(a)
    n = flat.size
    if n == 0 or flat.dtype not in _FAST:
        return cast("np.floating[Any]", np.median(flat))
    k = n // 2
    if n % 2:
        part = np.partition(flat, (k, n - 1))
        mid = part[k] + 0.0
    else:
        part = np.partition(flat, (k - 1, k, n - 1))
        mid = (0.0 + part[k - 1] + part[k]) / 2
    return cast("np.floating[Any]", part[-1] if np.isnan(part[-1]) else mid)


def norms(x: np.ndarray, axis: int, keepdims: bool = False) -> np.ndarray:
    """``np.linalg.norm(x, axis=axis, keepdims=keepdims)`` of a real float array, bit for bit:
    the square root of the sum of squares along ``axis``, summed as numpy sums them."""
    return np.asarray(np.sqrt((x * x).sum(axis=axis, keepdims=keepdims)))
