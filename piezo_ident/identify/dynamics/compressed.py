"""The step fit's least squares on n + 1 rows: the same Levenberg-Marquardt iterates, a fraction of the work.

MINPACK's Levenberg-Marquardt (``scipy.optimize.least_squares(method="lm")``) uses the residual
``r`` (m rows) only through its norm, and the Jacobian ``J`` (m x n) only through a QR factorisation:
its step, scaling, gradient test and predicted reduction depend on ``JᵀJ``, ``Jᵀr`` and ``‖r‖`` alone.
With ``[r J] = U T`` (``U`` m x (n+1) orthonormal, ``T`` upper triangular, ``T[0, 0] = ‖r‖``), the
problem of n + 1 rows

    g(θ) = (‖r(θ)‖, 0, ..., 0),      J_g(θ) = T[:, 1:]

has the same ``‖g‖``, ``J_gᵀJ_g = JᵀJ`` and ``J_gᵀg = Jᵀr`` at every point, so the optimiser takes the
same steps (in exact arithmetic) while its own QR is of an (n+1) x n matrix instead of m x n (m is
thousands of rows, n a dozen or two).  ``T`` is LAPACK's Householder QR (:func:`r_factor`,
``scipy.linalg.qr``), as stable as MINPACK's own.  (A compiled QR that skipped the zeros before each step
column made no whole command 2x faster: ``benchmarks/bench_numerics.py``.)  :func:`householder_r` is the
compiled QR for the starts' small problems, called from inside their compiled kernel.

References
----------
J. J. Moré, "The Levenberg-Marquardt algorithm: implementation and theory", Numerical Analysis,
Lecture Notes in Mathematics 630, 1978 (the step from R and Qᵀr).  G. H. Golub and C. F. Van Loan,
"Matrix Computations", 4th ed., 2013, section 5.2 (Householder QR).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def householder_r(at: np.ndarray) -> np.ndarray:
    """The R factor (k x k, upper triangular, ``R[0, 0] >= 0``) of ``A = at.T`` (m x k, m >= k) by Householder QR.

    ``at`` is ``A`` transposed, C-contiguous (each column of ``A`` a contiguous row), and is overwritten.
    The reflections of the columns to the right are dot products and updates along contiguous rows
    (reassociated sums: vectorised, rounding of the order of a plain dot product).
    """
    k, m = at.shape
    if m < k:
        raise ValueError("an R factor needs at least as many rows as columns")
    r = np.zeros((k, k))
    for j in range(k):
        _reflect(at, j, m, r)
    if r[0, 0] < 0.0:
        for c in range(k):
            r[0, c] = -r[0, c]
    return r


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"}, inline="always")
def _reflect(at, j, hi, r):
    """Step ``j`` of Householder QR on rows ``j:hi`` of ``at`` (columns as rows): row ``j`` of R into ``r``, the
    reflection applied to the columns to the right (two per pass over the reflector)."""
    k = at.shape[0]
    v = at[j, j:hi]
    norm2 = 0.0
    for i in range(v.size):
        norm2 += v[i] * v[i]
    norm = np.sqrt(norm2)
    if norm == 0.0:                   # a zero column: R[j, j] = 0, nothing to reflect
        for c in range(j + 1, k):
            r[j, c] = at[c, j]
        return
    alpha = -norm if v[0] > 0 else norm
    v0 = v[0] - alpha                 # v - alpha e1, with |v0| = |v[0]| + norm (no cancellation)
    vnorm2 = norm2 - v[0] * v[0] + v0 * v0
    v[0] = v0
    r[j, j] = alpha
    c = j + 1
    while c + 1 < k:                  # two columns per pass over v
        w1, w2 = at[c, j:hi], at[c + 1, j:hi]
        s1 = s2 = 0.0
        for i in range(v.size):
            s1 += v[i] * w1[i]
            s2 += v[i] * w2[i]
        f1, f2 = 2.0 * s1 / vnorm2, 2.0 * s2 / vnorm2
        for i in range(v.size):
            w1[i] -= f1 * v[i]
            w2[i] -= f2 * v[i]
        r[j, c], r[j, c + 1] = w1[0], w2[0]
        c += 2
    if c < k:
        w = at[c, j:hi]
        s1 = 0.0
        for i in range(v.size):
            s1 += v[i] * w[i]
        f1 = 2.0 * s1 / vnorm2
        for i in range(v.size):
            w[i] -= f1 * v[i]
        r[j, c] = w[0]


def r_factor(a: np.ndarray) -> np.ndarray:
    """An upper-triangular ``T`` with ``TᵀT = AᵀA`` and ``T[0, 0] >= 0`` for a tall ``A`` (m x k, m >= k).

    LAPACK's Householder QR (``scipy.linalg.qr``); ``a`` is not changed.  Its ``raw`` mode: the same LAPACK
    call as ``mode="r"``, whose R is the upper triangle of the whole m x k result (a pass over all m rows)
    where ``raw`` takes it from the first k rows only.

    Raises
    ------
    ValueError
        ``A`` has fewer rows than columns.
    """
    from scipy.linalg import qr

    if a.shape[0] < a.shape[1]:
        raise ValueError("an R factor needs at least as many rows as columns")
    t = qr(a, mode="raw", check_finite=False)[1]
    if t[0, 0] < 0.0:
        t[0] = -t[0]
    return t


class CompressedProblem:
    """``residual`` and ``jacobian`` of a step fit's problem on n + 1 rows (module docstring).

    Parameters
    ----------
    prob : Problem
        The step fit's problem, rows set.
    lay : Layout

    Notes
    -----
    The full residual at the last point is kept: MINPACK asks for the Jacobian where it has just
    evaluated the residual, and the forward differences of the dynamic parameters start from the
    model computed there.
    """

    def __init__(self, prob, lay):
        self.prob, self.lay = prob, lay
        self._at = None
        self._steps = self._r = None

    def _evaluate(self, theta: np.ndarray) -> None:
        if self._at is not None and np.array_equal(theta, self._at):
            return
        prob = self.prob
        steps = prob.step_part(theta, self.lay)
        model = prob.add_levels(steps.copy(), theta, self.lay)      # the steps stay: the differences' base
        self._at, self._steps, self._r = np.array(theta, dtype=float), steps, prob.weight * (model - prob.y)

    def residual(self, theta: np.ndarray) -> np.ndarray:
        """``(‖r‖, 0, ..., 0)``, ``lay.size + 1`` rows."""
        self._evaluate(theta)
        out = np.zeros(self.lay.size + 1)
        out[0] = np.sqrt(np.dot(self._r, self._r))
        return out

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """``T[:, 1:]`` of ``[r J] = U T``: (lay.size + 1, lay.size)."""
        self._evaluate(theta)
        at = np.empty((self.lay.size + 1, self.prob.n_rows))     # [r J] transposed, as the QR kernel takes it
        at[0] = self._r
        self.prob.jacobian(theta, self.lay, base_steps=self._steps, out_t=at[1:])
        return r_factor(at.T)[:, 1:]
