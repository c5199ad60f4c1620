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
