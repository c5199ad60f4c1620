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

from piezo_ident.errors import FitError
from piezo_ident.identify.dynamics.compressed import _reflect, householder_r
from piezo_ident.identify.dynamics.rational import LMResult


def install() -> None:
    """Replace the library calls of the dynamics fits by the hand-written ones, in this interpreter."""
    from piezo_ident.identify.dynamics import broadband, compressed, frequency

    for mod in (broadband, frequency):
        mod.levenberg_marquardt = levenberg_marquardt
        mod.least_squares_qr = least_squares_qr
    compressed.r_factor = lambda a: staircase_r(np.ascontiguousarray(a.T))


def levenberg_marquardt(fun, jac, x0, *, lower=None, upper=None, max_iter: int = 100, ftol: float = 1e-10,
                        gtol: float = 1e-9) -> LMResult:
    """Levenberg-Marquardt on the normal equations with Marquardt's diagonal scaling and box bounds.

    The normal equations (one BLAS product ``J^T J``) are several times cheaper than the QR of
    MINPACK on the 1e5-row problems of the broadband fit; the diagonal scaling keeps them
    conditioned for parameters of order one.  A parameter at a bound whose gradient pushes
    outward is held there.  Converged: the predicted relative decrease of the cost falls below
    ``ftol`` or the scaled gradient below ``gtol``; otherwise ``converged`` is False and
    ``message`` says why (the caller warns in its own words).
    """
    x = np.asarray(x0, dtype=float).copy()
    lo = np.full(x.size, -np.inf) if lower is None else np.asarray(lower, float)
    hi = np.full(x.size, np.inf) if upper is None else np.asarray(upper, float)
    x = np.minimum(np.maximum(x, lo), hi)          # np.clip's values, without its overhead in the loop below
    with np.errstate(all="ignore"):
        r = fun(x)
    cost = float(r @ r) if np.all(np.isfinite(r)) else np.inf
    if not np.isfinite(cost):
        raise FitError("the model cannot be evaluated at the starting point")
    with np.errstate(all="ignore"):
        j = jac(x, r)
    lam = 1e-3
    for it in range(1, max_iter + 1):
        g = j.T @ r
        a = j.T @ j
        diag = np.diag(a)
        d = np.maximum(diag, 1e-12 * max(float(np.max(diag)), 1e-300))
        free = ~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))
        every = bool(free.all())
        g_free, d_free = (g, d) if every else (g[free], d[free])
        if np.max(np.abs(g_free) / np.sqrt(d_free * max(cost, 1e-300)), initial=0.0) < gtol:
            return LMResult(x, cost, True, "gradient vanishes", it, r, j)
        # what the damping loop does not change, once per iteration
        a_free = a if every else a[np.ix_(free, free)]
        d_diag, minus_g = np.diag(d_free), -g_free
        while True:
            af = a_free + lam * d_diag
            try:
                solved = np.linalg.solve(af, minus_g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                if lam > 1e16:
                    return LMResult(x, cost, False, "the normal equations are singular", it, r, j)
                continue
            if every:
                step = solved
            else:
                step = np.zeros(x.size)
                step[free] = solved
            x_new = np.minimum(np.maximum(x + step, lo), hi)
            with np.errstate(all="ignore"):
                r_new = fun(x_new)
            c_new = float(r_new @ r_new) if np.isfinite(r_new).all() else np.inf
            if c_new < cost:
                break
            lam *= 10.0
            if lam > 1e16:
                # no step lowers the cost: a minimum to working precision when the gradient is small
                small = np.max(np.abs(g_free) / np.sqrt(d_free * max(cost, 1e-300)), initial=0.0) < 1e-5
                return LMResult(x, cost, bool(small), "no step lowers the cost", it, r, j)
        decrease = (cost - c_new) / cost
        x, r, cost = x_new, r_new, c_new
        lam = max(lam / 10.0, 1e-12)
        with np.errstate(all="ignore"):
            j = jac(x, r)
        if not np.all(np.isfinite(j)):
            return LMResult(x, cost, False, "the Jacobian is not finite", it, r, j)
        if decrease < ftol:
            return LMResult(x, cost, True, "the cost no longer decreases", it, r, j)
    return LMResult(x, cost, False, f"no convergence in {max_iter} iterations", max_iter, r, j)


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


