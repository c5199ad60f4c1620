"""The hand-written numerics the dynamics fits used before issue 19, kept as the benchmark's baseline.

``identify/dynamics/rational.py`` had a compiled Householder least squares and ``identify/dynamics/compressed.py``
a compiled "staircase" QR for the step fit's R factor: they were replaced by ``numpy.linalg.lstsq`` and
``scipy.linalg.qr`` because no whole command was 2x faster with them (bench_numerics.py measures it).  The
Levenberg-Marquardt on the normal equations, measured here against ``scipy.optimize.least_squares`` the same
way, went back into the package (``rational.levenberg_marquardt``): scipy's bounded methods left the start's
basin on two fits the tests hold.
:func:`install` puts them back into the running interpreter, in place of the library calls, so that one
benchmark run times both.  Not part of the package.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from piezo_ident.identify.dynamics.compressed import _reflect, householder_r


def install() -> None:
    """Replace the library calls of the dynamics fits by the hand-written ones, in this interpreter (the
    Levenberg-Marquardt is the package's own, ``rational.levenberg_marquardt``: nothing to replace)."""
    from piezo_ident.identify.dynamics import broadband, compressed, frequency

    for mod in (broadband, frequency):
        mod.least_squares_qr = least_squares_qr
    compressed.r_factor = lambda a: staircase_r(np.ascontiguousarray(a.T))


def least_squares_qr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``argmin |a x - b|`` by Householder QR of the column-scaled ``a`` (tall, real), compiled.

    LAPACK's QR and SVD of these small problems (every vector-fitting iteration) cost tens of
    milliseconds when OpenBLAS threads compete for a loaded machine, the compiled loop a fraction
    of one.  A column with no independent part gets a zero coefficient.
    """
    a = np.asarray(a, dtype=float)
    scale = np.linalg.norm(a, axis=0)
    scale[scale == 0] = 1.0
    return _householder_lstsq(np.asfortranarray(a / scale), np.asarray(b, dtype=float).copy()) / scale


@njit(cache=True, nogil=True)
def _householder_lstsq(a, b):
    m, n = a.shape
    r = a.copy()
    y = b.copy()
    for j in range(n):
        norm = 0.0
        for i in range(j, m):
            norm += r[i, j] * r[i, j]
        norm = np.sqrt(norm)
        if norm == 0.0:
            continue
        alpha = -norm if r[j, j] > 0 else norm
        v = r[j:, j].copy()
        v[0] -= alpha
        vv = 0.0
        for i in range(v.size):
            vv += v[i] * v[i]
        if vv == 0.0:
            continue
        for k in range(j, n):
            dot = 0.0
            for i in range(v.size):
                dot += v[i] * r[j + i, k]
            f = 2.0 * dot / vv
            for i in range(v.size):
                r[j + i, k] -= f * v[i]
        dot = 0.0
        for i in range(v.size):
            dot += v[i] * y[j + i]
        f = 2.0 * dot / vv
        for i in range(v.size):
            y[j + i] -= f * v[i]
    x = np.zeros(n)
    big = 0.0
    for j in range(n):
        big = max(big, abs(r[j, j]))
    for j in range(n - 1, -1, -1):
        if abs(r[j, j]) <= 1e-13 * big:
            continue
        acc = y[j]
        for k in range(j + 1, n):
            acc -= r[j, k] * x[k]
        x[j] = acc / r[j, j]
    return x



@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def staircase_r(at: np.ndarray) -> np.ndarray:
    """:func:`householder_r` of ``A = at.T`` (m x k) for columns that start late: the same R (to rounding and
    the signs of rows 1 and on), with the work of the zeros before each column's first nonzero left out.

    A step column of a step fit is zero before its step.  The rows are taken in reverse order (which
    leaves ``AᵀA`` and hence R as they are) and the columns by increasing length of what remains, so
    that each column's Householder reflection spans only the rows where it or an earlier reflection
    left something: ``R_p`` of the permuted columns.  ``R_p`` with its columns put back in their order is
    ``k x k`` with the same ``AᵀA``; its own QR (:func:`householder_r`, k x k) is R.  ``at`` is not changed.
    """
    k, m = at.shape
    if m < k:
        raise ValueError("an R factor needs at least as many rows as columns")
    length = np.empty(k, dtype=np.int64)      # rows up to the last nonzero, in reversed order
    for c in range(k):
        first = m
        for i in range(m):
            if at[c, i] != 0.0:
                first = i
                break
        length[c] = m - first
    order = np.argsort(length, kind="mergesort")
    w = np.empty((k, m))
    for j in range(k):
        src = at[order[j]]
        for i in range(m):
            w[j, i] = src[m - 1 - i]
    rp = np.zeros((k, k))
    reach = 0
    for j in range(k):
        reach = max(reach, length[order[j]], j + 1)     # this column is zero past ``reach`` (and so are later ones' updates)
        _reflect(w, j, min(reach, m), rp)
    back = np.empty((k, k))                  # back[c] = column c of A's R_p, in A's order (R_p transposed)
    for j in range(k):
        for i in range(k):
            back[order[j], i] = rp[i, j]
    return householder_r(back)


