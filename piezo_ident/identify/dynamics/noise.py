"""Noise estimates of a frequency response, for choosing the order and for saying when a fit is poor.

Three estimates, each of the RMS of a weighted complex residual ``r_k`` (ordered by frequency):

* **model-free** (:func:`difference_noise`): robust second differences of the data at lags 1, 2 and 4; the
  largest of the three, so that noise correlated between neighbouring points (a windowed H1 estimate, a
  smoothed analyser trace) is not under-estimated the way the lag-1 difference alone does it;
* **from the richest model** (:func:`residual_noise`): the residual of the highest-order fit the search may
  use, corrected for its degrees of freedom, with the correlation of neighbouring residuals measured
  (:func:`correlation_inflation`): correlated noise carries fewer independent points than it has, and the
  order criterion must count those, not the points;
* **from the coherence** (:func:`coherence_noise`): the relative variance of an H1 estimate of ``n``
  averages is ``(1 - coh^2) / (n coh^2)`` (Bendat and Piersol), when the number of averages is known.
"""

from __future__ import annotations

import numpy as np

#: lags of the model-free estimate
DIFFERENCE_LAGS = (1, 2, 4)
#: neighbour lags over which the residual's correlation is summed
CORRELATION_LAGS = 8


def difference_noise(r: np.ndarray, lags=DIFFERENCE_LAGS) -> float:
    """RMS of the noise in a complex sequence from its robust second differences (largest over ``lags``).

    ``|r[k+L] - 2 r[k] + r[k-L]|^2`` of white complex noise of variance ``s^2`` is exponential with mean
    ``6 s^2`` and median ``6 s^2 ln 2``; a smooth trend is removed by the difference and the median ignores
    the few points of a sharp one.
    """
    r = np.asarray(r, dtype=complex)
    best = 0.0
    for lag in lags:
        if r.size < 2 * lag + 5:
            continue
        d = r[2 * lag:] - 2.0 * r[lag:-lag] + r[:-2 * lag]
        best = max(best, float(np.sqrt(np.median(np.abs(d) ** 2) / (6.0 * np.log(2.0)))))
    return best


def correlation_inflation(r: np.ndarray, lags: int = CORRELATION_LAGS) -> float:
    """Variance inflation ``1 + 2 sum_k rho_k (1 - k / (L + 1))`` of a residual from its neighbour correlation.

    ``rho_k`` is the real part of the normalised lag-k autocorrelation of the complex residual (negative values
    clipped to 0); 1 for white noise, about ``(1 + rho) / (1 - rho)`` for AR(1) noise of coefficient ``rho``.
    """
    r = np.asarray(r, dtype=complex)
    r = r - np.mean(r)
    total = float(np.vdot(r, r).real)
    if total <= 0 or r.size < 4 * lags:
        return 1.0
    kappa = 1.0
    for k in range(1, lags + 1):
        rho = float(np.vdot(r[:-k], r[k:]).real) / total
        kappa += 2.0 * max(rho, 0.0) * (1.0 - k / (lags + 1.0))
    return kappa


def residual_noise(cost: float, n_residuals: int, n_parameters: int) -> float:
    """RMS noise per complex point from a weighted sum of squares over ``n_residuals`` real residuals."""
    return float(np.sqrt(2.0 * cost / max(n_residuals - n_parameters, 1)))


def coherence_noise(weight: np.ndarray, coherence: np.ndarray, averages: int) -> float:
    """RMS of the weighted relative residual expected from the coherence of an H1 estimate of ``averages``."""
    c2 = np.maximum(np.asarray(coherence, dtype=float) ** 2, 1e-12)
    return float(np.sqrt(np.mean(weight**2 * (1.0 - c2) / (averages * c2))))


def sandwich_covariance(jac: np.ndarray, residual: np.ndarray, lags: int | None = None) -> np.ndarray:
    """Covariance of least-squares parameters whose residuals are correlated between neighbouring points.

    ``A^-1 S A^-1`` with ``A = J^T J`` and ``S`` the Newey-West (Bartlett-weighted, ``lags`` neighbours) sum of
    the per-point score products ``g_k g_{k+l}^T``, ``g_k = J_k^T r_k`` over the real and imaginary rows of
    point ``k``.  For white residuals it equals ``s^2 (J^T J)^-1`` to sampling error; for correlated ones it
    widens the standard deviations by what the correlation costs (``s^2 (J^T J)^-1`` assumes independent points).

    Parameters
    ----------
    jac : ndarray, shape (2M, p)
        Jacobian, real rows of the M points first, then their imaginary rows.
    residual : ndarray, shape (2M,)
        The residual in the same layout.
    lags : int, optional
        Neighbours summed; default from the residual's lag-1 correlation ``rho``: ``4 / (1 - rho)``, 8 to 64
        (the Bartlett window must span the correlation, which decays like ``rho^k``).
    """
    m = residual.size // 2
    if lags is None:
        r = residual[:m] + 1j * residual[m:]
        r = r - np.mean(r)
        rho = float(np.vdot(r[:-1], r[1:]).real / max(float(np.vdot(r, r).real), 1e-300)) if m > 2 else 0.0
        lags = int(np.clip(np.ceil(4.0 / max(1.0 - max(rho, 0.0), 1e-3)), CORRELATION_LAGS, 64))
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0] = 1.0
    js = jac / scale
    g = js[:m] * residual[:m, None] + js[m:] * residual[m:, None]           # scores per point, (M, p)
    s = g.T @ g
    for lag in range(1, lags + 1):
        c = g[lag:].T @ g[:-lag]
        s += (1.0 - lag / (lags + 1.0)) * (c + c.T)
    a_inv = np.linalg.pinv(js.T @ js, rcond=1e-13, hermitian=True)
    cov = a_inv @ s @ a_inv
    dof = m * 2 / max(m * 2 - jac.shape[1], 1)
    return dof * 0.5 * (cov + cov.T) / np.outer(scale, scale)
