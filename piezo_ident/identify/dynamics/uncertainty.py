"""Uncertainty of a fitted D(s): parameter covariance from the Jacobian, propagated to the roots.

Standard deviations come from ``s^2 (J^T J)^-1`` at the optimum, with ``J`` on the fitted rows and
``s^2`` the larger of ``RSS / (rows - parameters)`` on those rows and of the same on all samples; with
white noise this is the all-sample covariance (a block mean of n samples has variance sigma^2 / n,
its weight sqrt(n) restores it), and when block means scatter more than white noise implies (drift,
coloured noise) the rows' ``s^2`` grows with them instead of the result being over-confident.
When the noise is coloured (a sensor's anti-alias filter, vibration, a residual of unmodelled slow
dynamics), ``s^2 (J^T J)^-1`` is over-confident however ``s^2`` is taken: neighbouring samples carry less
than independent ones.  :func:`coloured_noise_covariance` then gives the sandwich
``(J^T J)^-1 H^T Sigma H (J^T J)^-1`` of the least squares on the rows, with ``H`` the rows' Jacobian spread
back over the samples each row averages and ``Sigma`` the covariance of an AR noise model fitted to the
residual of every sample (Yule-Walker, order by AIC); the step fit reports it instead of the white
estimate when its variances are larger on average (with white residuals the two differ by one common factor).
Propagated to the zeros, the poles and the high-frequency gain to first order, jointly (the
covariance of the roots' real and imaginary parts, cross terms included).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.identify.dynamics.layout import Layout
from piezo_ident.identify.dynamics.text import fmt_root
from piezo_ident.identify.dynamics.numdiff import finite_differences

#: the largest order of the residual's AR noise model (:func:`ar_noise_model`)
MAX_NOISE_AR_ORDER = 20
#: samples filtered at once by :func:`coloured_noise_covariance`
_CHUNK = 65_536

#: a root whose standard deviation exceeds this fraction of its magnitude is reported as poorly determined
POORLY_DETERMINED_REL_STD = 0.5


@dataclass(frozen=True)
class RootUncertainty:
    """A zero or pole with the standard deviations of its real and imaginary parts (rad/s)."""

    value: complex
    std_re: float
    std_im: float

    @property
    def relative_std(self) -> float:
        return float(np.hypot(self.std_re, self.std_im) / max(abs(self.value), 1e-300))

    def to_list(self) -> list[float]:
        return [float(self.std_re), float(self.std_im)]


@dataclass(frozen=True)
class DynamicsUncertainty:
    """What the covariance of the parameters says about D(s).

    Attributes
    ----------
    zeros_std, poles_std : list of RootUncertainty
        One per zero / pole, in the order of ``Dynamics.zeros`` / ``Dynamics.poles``.
    gain_std : float
        Standard deviation of the high-frequency gain ``k`` of D(s).
    roots_covariance : dict
        ``{"parameters": [[kind, index, part], ...], "matrix": [[...], ...]}`` (:func:`roots_covariance`).
    """

    zeros_std: list
    poles_std: list
    gain_std: float
    roots_covariance: dict


def parameter_covariance(resid: np.ndarray, jac: np.ndarray, full_resid: np.ndarray) -> tuple[np.ndarray, float]:
    """``(s^2 (J^T J)^-1, s2_all)``: the covariance of the parameters and the all-sample residual variance.

    Parameters
    ----------
    resid : ndarray, shape (rows,)
        Weighted residual on the fitted rows at the optimum.
    jac : ndarray, shape (rows, parameters)
        Its Jacobian.
    full_resid : ndarray, shape (samples,)
        Residual on every sample of the records, µm.
    """
    n, p = resid.size, jac.shape[1]
    n_all = int(full_resid.size)
    s2_all = float(full_resid @ full_resid) / max(n_all - p, 1)
    # J on the fitted rows: every transient sample, sqrt(n)-weighted block means of the settled parts.
    # With white noise the rows' s2 and the all-sample s2 both estimate sigma^2; if block means scatter
    # more than white noise implies (drift, coloured noise) the rows' s2 grows: take the larger
    s2 = max(float(resid @ resid) / (n - p), s2_all)
    # s^2 (J^T J)^-1 with the columns scaled to unit norm (pseudo-inverse if rank-deficient)
    inverse, scale = _scaled_normal_inverse(jac)
    cov = s2 * inverse / np.outer(scale, scale)
    return cov, s2_all


def _scaled_normal_inverse(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pinv(J_s^T J_s), scale)`` with ``J_s = J / scale`` (columns of unit norm; pseudo-inverse if rank-deficient)."""
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0] = 1.0
    js = jac / scale
    return np.linalg.pinv(js.T @ js, rcond=1e-13, hermitian=True), scale


def ar_noise_model(residuals: list, max_order: int = MAX_NOISE_AR_ORDER) -> tuple[np.ndarray, float]:
    """``(a, s2)``: an AR model ``a[0] e_k + a[1] e_{k-1} + ... = eps_k`` (``a[0] = 1``) of the residuals and the
    variance ``s2`` of its innovations ``eps``.

    Yule-Walker on the biased autocovariance pooled over the records (each about its own mean), which makes
    the model stable; the order (0 to ``max_order``) is the one of least AIC.  White residuals get order 0 or
    a model within sampling error of it.
    """
    from scipy.linalg import solve_toeplitz

    lags = max_order + 1
    acov, n_all = np.zeros(lags), 0
    for e in residuals:
        e = np.asarray(e, dtype=float) - np.mean(e)
        n = e.size
        if n <= 2 * lags:
            continue
        f = np.fft.rfft(e, 2 * n)
        acov += np.fft.irfft(f * np.conj(f), 2 * n)[:lags]
        n_all += n
    if n_all == 0 or acov[0] <= 0.0:
        return np.array([1.0]), float(acov[0] / max(n_all, 1))
    acov /= n_all
    best_aic, best = n_all * np.log(acov[0]), (np.array([1.0]), float(acov[0]))
    for order in range(1, max_order + 1):
        phi = solve_toeplitz(acov[:order], acov[1:order + 1], check_finite=False)
        s2 = float(acov[0] - phi @ acov[1:order + 1])
        if not s2 > 0.0:
            break
        aic = n_all * np.log(s2) + 2 * order
        if aic < best_aic:
            best_aic, best = aic, (np.concatenate([[1.0], -phi]), s2)
    return best


def coloured_noise_covariance(jac: np.ndarray, row_a: list, row_b: list, row_slices: list, weight: np.ndarray,
                              residuals: list) -> np.ndarray:
    """The covariance of a step fit's parameters under the AR noise model of its residual (module docstring).

    Parameters
    ----------
    jac : ndarray, shape (rows, parameters)
        The Jacobian of the weighted residual on the fitted rows.
    row_a, row_b, row_slices : list
        Per record: the first sample of each row, one past its last, and its rows in ``jac``; the rows of a
        record cover its samples in order (:class:`piezo_ident.identify.dynamics.rows.Problem`).
    weight : ndarray, shape (rows,)
        The rows' weights (a row is ``weight`` times the mean of its samples).
    residuals : list of ndarray
        Per record, the residual on every sample.

    Notes
    -----
    A row's noise is ``weight / n`` times the sum of its samples' noise, so the rows' noise is ``W e`` with
    ``W`` (rows x samples) that map, and the least squares' parameter error ``(J^T J)^-1 J^T W e``.  With the
    AR model ``A e = eps`` (``A`` the lower-triangular Toeplitz matrix of ``a``), ``Sigma = s2 A^-1 A^-T``, and
    ``H^T Sigma H = s2 G^T G`` with ``H = W^T J`` and ``G = A^-T H``: ``H`` filtered by ``1 / a`` backwards in
    time, in chunks.  The record's start is treated as the AR model's (zero initial state), which for a
    record much longer than the noise's correlation time changes nothing.
    """
    from scipy.signal import lfilter

    a, s2 = ar_noise_model(residuals)
    p = jac.shape[1]
    meat = np.zeros((p, p))
    order = a.size - 1
    for ra, rb, sl in zip(row_a, row_b, row_slices):
        length = (rb - ra).astype(np.int64)
        per_sample = jac[sl] * (weight[sl] / length)[:, None]
        rows_at = np.repeat(np.arange(length.size), length)          # the row of every sample, in time order
        zi = np.zeros((order, p)) if order else None
        for stop in range(rows_at.size, 0, -_CHUNK):                 # backwards in time
            start = max(stop - _CHUNK, 0)
            h = per_sample[rows_at[start:stop][::-1]]
            if order:
                g, zi = lfilter([1.0], a, h, axis=0, zi=zi)
            else:
                g = h
            meat += g.T @ g
    meat *= s2
    bread, scale = _scaled_normal_inverse(jac)
    cov = bread @ (meat / np.outer(scale, scale)) @ bread
    return 0.5 * (cov + cov.T) / np.outer(scale, scale)


def dynamics_uncertainty(lay: Layout, theta: np.ndarray, cov: np.ndarray, zeros, poles) -> DynamicsUncertainty:
    """The parameter covariance ``cov`` propagated to the zeros, poles and gain of D(s) (first order)."""
    zstd = _to_uncertainty(zeros, _zero_grads(zeros, theta[lay.num_slice], lay), cov[lay.num_slice, lay.num_slice])
    pstd = _to_uncertainty(poles, _pole_grads(poles, theta[lay.den_slice], lay), cov[lay.den_slice, lay.den_slice])
    return DynamicsUncertainty(zstd, pstd, _gain_std(lay, theta, cov), roots_covariance(zeros, poles, theta, cov, lay))


def roots_covariance(zeros, poles, theta: np.ndarray, cov: np.ndarray, lay: Layout) -> dict:
    """Joint covariance of the zeros' and poles' real and imaginary parts (rad/s)², cross terms included.

    One entry per real root (its real part) and two per conjugate pair (the member with
    a positive imaginary part); ``parameters`` names them as ``[kind, index, part]``, the
    index into the section's ``zeros`` or ``poles``.  A zero and a pole that nearly cancel
    move together: their separate standard deviations overstate what D(s) can be off by.
    """
    rows, labels = [], []
    for kind, roots, grads, sl in (
            ("zero", zeros, _zero_grads(zeros, theta[lay.num_slice], lay), lay.num_slice),
            ("pole", poles, _pole_grads(poles, theta[lay.den_slice], lay), lay.den_slice)):
        for i, (r, g) in enumerate(zip(roots, grads)):
            if r.imag < 0:
                continue
            full = np.zeros(lay.n_dyn, dtype=complex)
            full[sl] = g
            rows.append(full.real)
            labels.append([kind, i, "re"])
            if r.imag > 0:
                rows.append(full.imag)
                labels.append([kind, i, "im"])
    if not rows:
        return {"parameters": [], "matrix": []}
    jr = np.array(rows)
    c = jr @ cov[: lay.n_dyn, : lay.n_dyn] @ jr.T
    c = 0.5 * (c + c.T)
    return {"parameters": labels, "matrix": [[float(x) for x in row] for row in c]}


def poorly_determined(unc: DynamicsUncertainty) -> list[str]:
    """The roots whose relative standard deviation exceeds ``POORLY_DETERMINED_REL_STD``, as text."""
    poor = []
    for kind, roots in (("zero", unc.zeros_std), ("pole", unc.poles_std)):
        for ru in roots:
            if ru.value.imag < 0:
                continue
            if not ru.relative_std <= POORLY_DETERMINED_REL_STD:
                poor.append(f"{kind} {fmt_root(ru.value)} rad/s (std {np.hypot(ru.std_re, ru.std_im):.3g}, "
                            f"{100 * ru.relative_std:.0f} %)")
    return poor


def poorly_determined_warning(poor: list[str], unc: DynamicsUncertainty, n_zeros: int, n_poles: int,
                              misfit: bool) -> str:
    """The warning about poorly determined roots, naming zero-pole pairs that nearly cancel."""
    cancel = []
    pstd = unc.poles_std
    for zu in unc.zeros_std:
        if zu.value.imag < 0 or not pstd:
            continue
        pu = min(pstd, key=lambda q: abs(zu.value - q.value))
        gap = abs(zu.value - pu.value)
        spread = np.hypot(zu.std_re, zu.std_im) + np.hypot(pu.std_re, pu.std_im)
        if gap < 0.3 * abs(pu.value) and gap < max(0.05 * abs(pu.value), spread):
            cancel.append(f"zero {fmt_root(zu.value)} and pole {fmt_root(pu.value)}")
    # with a misfit, a too low order is the likelier cause: do not advise a lower one
    hint = (f" ({'; '.join(cancel)} nearly cancel: the data support a lower order)"
            if cancel and not misfit else "")
    advice = (f"; a model with fewer zeros/poles (now {n_zeros}/{n_poles}) or a cleaner step would pin them down"
              if not misfit else "; the model does not describe the step (see the warning above)")
    return ("the data do not determine these parameters of D(s) well (relative std over "
            f"{100 * POORLY_DETERMINED_REL_STD:.0f} %): " + "; ".join(poor) + hint + advice)


def _to_uncertainty(roots, grads, cov) -> list[RootUncertainty]:
    out = []
    for r, g in zip(roots, grads):
        jr = np.vstack([g.real, g.imag])
        c = jr @ cov @ jr.T
        out.append(RootUncertainty(complex(r), float(np.sqrt(max(c[0, 0], 0.0))), float(np.sqrt(max(c[1, 1], 0.0)))))
    return out


def _zero_grads(zeros, c, lay: Layout) -> list[np.ndarray]:
    """d zero / d theta[num_slice] for each zero."""
    grads = []
    for z in zeros:
        x = z / lay.omega
        dn = sum(i * c[i - 1] * x ** (i - 1) for i in range(1, lay.nz + 1))
        dn = dn if abs(dn) > 1e-300 else 1e-300
        grads.append(np.array([-(x**i) / dn * lay.omega for i in range(1, lay.nz + 1)], dtype=complex))
    return grads


def _pole_grads(poles, td, lay: Layout) -> list[np.ndarray]:
    """d pole / d theta[den_slice] for each pole."""
    grads = []
    for k, p in enumerate(poles):
        g = np.zeros(lay.np_, dtype=complex)
        q = k // 2
        if q < lay.n_quad:
            a1 = lay.omega * np.exp(td[2 * q])
            a0 = lay.omega**2 * np.exp(td[2 * q + 1])
            dq = 2 * p + a1
            if abs(dq) < 1e-6 * abs(p):
                dq = 1e-6 * abs(p)
            g[2 * q] = -p * a1 / dq
            g[2 * q + 1] = -a0 / dq
        else:
            g[-1] = p
        grads.append(g)
    return grads


def _gain_std(lay: Layout, theta: np.ndarray, cov: np.ndarray) -> float:
    def gain(t):
        num, _ = lay.tf_s(t)
        return num[0]

    g = np.zeros(lay.size)
    g[: lay.n_dyn] = finite_differences(gain, theta, range(lay.n_dyn), central=True)
    return float(np.sqrt(max(g @ cov @ g, 0.0)))
