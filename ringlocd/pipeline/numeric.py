"""Two numpy functions the per-ring stages call thousands of times per frame, bit for bit.

Each ring's work is many small array operations, and on arrays of a few hundred elements
``np.median`` and ``np.linalg.norm`` spend most of their time in generic Python (axis handling,
dtype coercion, NaN bookkeeping): about a tenth of a ring's time between them. These do the same
arithmetic in the same order for the cases the pipeline uses, so every pose keeps its bits
(``tests/test_stages.py`` checks them against numpy's).
"""

from __future__ import annotations

import numpy as np


def median(a: np.ndarray) -> float:
    """``float(np.median(a))`` over all of ``a``, bit for bit: NaN where ``a`` holds a NaN.

    numpy partitions at the middle (and at the end, where the NaNs go) and averages the middle
    one or two as ``np.mean`` does; so does this. Other than float arrays go to numpy itself.
    """
    flat = np.ravel(a)
    n = flat.size
    if n == 0 or flat.dtype.kind != "f":
        return float(np.median(flat))
    k = n // 2
    if n % 2:
        part = np.partition(flat, (k, n - 1))
        mid = part[k]
    else:
        part = np.partition(flat, (k - 1, k, n - 1))
        mid = (part[k - 1] + part[k]) / 2
    return float("nan") if np.isnan(part[-1]) else float(mid)


def norms(x: np.ndarray, axis: int = -1, keepdims: bool = False) -> np.ndarray:
    """``np.linalg.norm(x, axis=axis, keepdims=keepdims)`` of a real float array, bit for bit:
    the square root of the sum of squares along ``axis``, summed as numpy sums them."""
    return np.asarray(np.sqrt((x * x).sum(axis=axis, keepdims=keepdims)))
