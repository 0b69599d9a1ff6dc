"""Compiled inner loops: :func:`njit` is numba's ``njit`` with the project's settings.

The loops that run per point or per iteration on every fruit of every frame are compiled (the
OPTICS ordering, RANSAC's scoring, the Levenberg-Marquardt steps of the sphere and outline fits,
the outline's edge probes and colour-edge snap, mask growth's scan): in NumPy their cost is the
per-call overhead of many small array operations on a few hundred points, not arithmetic. Compiled code
is cached on disk (numba's ``cache=True``), so only the first run after an install compiles it
(seconds). :func:`median` and :func:`percentiles` are NumPy's, without its per-call overhead.
``NUMBA_DISABLE_JIT=1`` runs the same functions as plain Python (for debugging).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["lateral_extent", "median", "njit", "percentiles", "solve_small"]


def njit(fn):
    """``numba.njit`` with on-disk caching and without the GIL (a pure function of arrays)."""
    return numba.njit(cache=True, nogil=True)(fn)


@njit
def solve_small(a, b):
    """``(x, ok)``: the solution of ``a x = b`` for a small (K, K) ``a`` and (K,) ``b`` by
    Gaussian elimination with partial pivoting (``a`` and ``b`` are left as they are); ``ok`` is
    False, and ``x`` meaningless, where ``a`` is singular to working precision."""
    k = a.shape[0]
    m = a.copy()
    x = b.copy()
    scale = 0.0
    for i in range(k):
        for j in range(k):
            scale = max(scale, abs(m[i, j]))
    if not scale > 0.0 or not np.isfinite(scale):
        return x, False
    for col in range(k):
        piv = col
        for i in range(col + 1, k):
            if abs(m[i, col]) > abs(m[piv, col]):
                piv = i
        if abs(m[piv, col]) <= 1e-300 * scale:
            return x, False
        if piv != col:
            for j in range(k):
                m[col, j], m[piv, j] = m[piv, j], m[col, j]
            x[col], x[piv] = x[piv], x[col]
        for i in range(col + 1, k):
            f = m[i, col] / m[col, col]
            if f != 0.0:
                for j in range(col, k):
                    m[i, j] -= f * m[col, j]
                x[i] -= f * x[col]
    for i in range(k - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, k):
            s -= m[i, j] * x[j]
        x[i] = s / m[i, i]
    return x, True


@njit
def median(x):
    """``np.median`` of a non-empty 1-D float array, the same number at a tenth of the cost
    (NumPy's per-call overhead dominates on the few hundred values of one fruit)."""
    return np.median(x)


@njit
def percentiles(x, q):
    """``np.percentile(x, q)`` (linear interpolation, NumPy's default) of a non-empty 1-D float
    array for (K,) percentages ``q``, computed as NumPy does (the same numbers): the two order
    statistics around each rank by partial sorts, O(N) each."""
    n = len(x)
    out = np.empty(len(q))
    for k in range(len(q)):
        idx = (q[k] / 100.0) * (n - 1)
        lo = min(max(int(np.floor(idx)), 0), n - 1)
        part = np.partition(x, lo)
        a = part[lo]
        b = part[lo + 1 :].min() if lo + 1 < n else a
        t = idx - lo
        # NumPy's _lerp: from the nearer end, so that t = 1 gives b exactly.
        out[k] = a + (b - a) * t if t < 0.5 else b - (b - a) * (1.0 - t)
    return out


@njit
def lateral_extent(p):
    """The larger of the x and y extents (max - min) of (N, 3) points, N >= 1."""
    x0 = x1 = p[0, 0]
    y0 = y1 = p[0, 1]
    for i in range(1, p.shape[0]):
        x0, x1 = min(x0, p[i, 0]), max(x1, p[i, 0])
        y0, y1 = min(y0, p[i, 1]), max(y1, p[i, 1])
    return max(x1 - x0, y1 - y0)
