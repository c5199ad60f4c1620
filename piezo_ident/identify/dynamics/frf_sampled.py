"""The exact ZOH-sampled response of ``K D(s) exp(-s delay)`` in partial fractions, and its Jacobian, for any order.

A response measured on the sampled rig (ZOH input, the sensor read just before the new input) is
``H(z) = (1 - z^-1) Z{ step response sampled at kT- }``.  With ``D(s) = d + sum_i r_i / (s - p_i)`` (distinct
poles, ``d`` nonzero only when D has as many zeros as poles) and the delay ``(m + f) T`` (``m`` whole samples,
``0 <= f < 1``), the step response of the delayed path at ``kT-`` (``k >= 1``) is
``d + sum_i (r_i / p_i) (e^(p_i (k - f) T) - 1)``, which sums to::

    H(z) = K z^-(m+1) [ d + sum_i r_i g_i(z) ],
    g_i(z) = ((alpha_i - 1) + z^-1 (lambda_i - alpha_i)) / (p_i (1 - lambda_i z^-1)),
    lambda_i = e^(p_i T),   alpha_i = e^(p_i (1 - f) T),

the same model as :func:`~piezo_ident.models.sampling.zoh_sensor_tf_ss` (the one implementation of the ZOH,
which this module is tested against), written so that it stays exact at 24 poles: the polynomial
``b(z^-1) / a(z^-1)`` of that function has coefficients that cancel to many digits when a creep pole sits at
1 Hz and modes at kHz (``a``'s roots crowd ``z = 1``).  The per-pole differences of nearly equal exponentials
are ``expm1``s.  ``H`` is holomorphic in each ``p_i`` and ``r_i``, so the Jacobian with respect to the fit's real
parameters is ``dH/d(p, r, d)`` (analytic, one pass over the points) times ``d(p, r, d)/dtheta`` (exact for the
zeros' parameters, central differences of the cheap map from the poles' parameters to the roots and residues).
"""

from __future__ import annotations

import numpy as np

from piezo_ident.identify.dynamics.modal import cexpm1
from piezo_ident.identify.dynamics.rational import RationalForm
from piezo_ident.models.sampling import split_delay

#: relative step of the central differences of the map theta -> (poles, residues, direct term)
ROOT_STEP = 1e-6
#: relative distance below which two poles count as one repeated pole, and by which they are moved apart
SPLIT = 1e-8
#: poles closer than this (relative) make the map to the residues too steep to difference (the residues grow as
#: 1 / gap, and a pair near zeta = 1 moves as 1 / sqrt(zeta - 1): 40 % off at a 3 % gap, 4e-4 at 9 %, 4e-7 at
#: 28 %): the parameters' columns of the Jacobian are then central differences of the response itself, with a
#: step (relative, in the log parameters) whose truncation, 1e-6, and whose rounding at an exact double pole,
#: 1e-5 (the split response is exact to 1e-8), are both far below what a step of the fit needs
CLOSE_POLES = 0.3
RESPONSE_STEP = 1e-3


def form_poles(form: RationalForm, theta: np.ndarray) -> np.ndarray:
    """The poles of ``form`` at ``theta`` as :meth:`RationalForm.roots` orders them, without its zeros (vectorised)."""
    npq = form.n_pq
    wn = form.omega_ref * np.exp(theta[0:2 * npq:2])
    zeta = np.exp(theta[1:2 * npq:2])
    poles = np.empty(form.np_, dtype=complex)
    under = zeta < 1.0
    root = np.sqrt(np.abs(1.0 - zeta * zeta))
    first = np.where(under, -zeta * wn + 1j * wn * root, -wn * (zeta + root))
    second = np.where(under, np.conj(first), wn * wn / np.where(under, 1.0, first.real))
    poles[0:2 * npq:2], poles[1:2 * npq:2] = first, second
    if form.n_pl:
        poles[-1] = -form.omega_ref * np.exp(theta[2 * npq])
    return poles


def split_repeated(poles: np.ndarray) -> np.ndarray:
    """The poles with each repeated one moved apart, so that partial fractions exist.

    A pole that repeats earlier ones (to :data:`SPLIT` relative) is scaled by ``1 + delta c``, ``c`` the number of
    earlier poles it repeats, ``delta = eps^(1/m)`` for a pole repeated ``m`` times.  Partial fractions of ``m``
    poles a relative ``delta`` apart have residues of size ``delta^(1 - m)`` that cancel to ``eps delta^(1 - m)``,
    while the split moves the response by about ``delta``: ``eps^(1/m)`` balances the two (1.5e-8 for a double
    pole, 6e-6 for a triple one) near the poles; far above them the relative error grows as ``(w / |p|)^(m - 1)``
    (1e-3 measured for a triple pole at 30 times its frequency).  A pole and its conjugate repeat the same earlier
    ones, so conjugate pairs stay pairs and real poles real.

    Parameters
    ----------
    poles : numpy.ndarray of complex, shape (n,)

    Returns
    -------
    numpy.ndarray of complex, shape (n,)
        ``poles`` itself when none repeats.
    """
    if poles.size < 2:
        return poles
    mag = np.maximum(np.abs(poles[:, None]), np.abs(poles[None, :]))
    close = np.abs(poles[:, None] - poles[None, :]) <= SPLIT * mag
    count = np.tril(close, k=-1).sum(axis=1)
    if not count.any():
        return poles
    delta = np.finfo(float).eps ** (1.0 / close.sum(axis=1))
    return poles * (1.0 + delta * count)


def _closest_poles(poles: np.ndarray) -> float:
    """The smallest distance between two poles relative to the larger one (inf for fewer than two)."""
    if poles.size < 2:
        return np.inf
    gap = np.abs(poles[:, None] - poles[None, :]) / np.maximum(np.abs(poles[:, None]), np.abs(poles[None, :]))
    gap[np.diag_indices_from(gap)] = np.inf
    return float(gap.min())


def _zero_factors(form: RationalForm, theta: np.ndarray, poles: np.ndarray):
    """Per zero factor: ``(indices in theta, value at the poles, [d value / d theta_k at the poles])``."""
    out = []
    i = form.np_
    for q in range(form.n_zq):
        y = poles / form.zero_scales[q]
        out.append(((i, i + 1), 1.0 + theta[i] * y + theta[i + 1] * y * y, (y, y * y)))
        i += 2
    if form.n_zl:
        y = poles / form.zero_scales[-1]
        out.append(((i,), 1.0 + theta[i] * y, (y,)))
    return out


def _leading(form: RationalForm, theta: np.ndarray, skip: int | None = None) -> float:
    """The leading coefficient of the numerator (the factor holding ``theta[skip]`` left out, for its derivative)."""
    lead = 1.0
    i = form.np_
    for q in range(form.n_zq):
        if skip != i + 1:
            lead *= theta[i + 1]
        lead /= form.zero_scales[q] ** 2
        i += 2
    if form.n_zl:
        if skip != i:
            lead *= theta[i]
        lead /= form.zero_scales[-1]
    return lead


def partial_fractions(form: RationalForm, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, complex]:
    """``(poles, residues, d)`` of D(s) = d + sum r_i / (s - p_i), straight from the form's parameters.

    ``D(s) = N(s) / prod(1 - s / p_j)`` with ``N`` the product of the zero factors (``N(0) = 1``), so
    ``r_i = -p_i N(p_i) / prod_{j != i} (1 - p_i / p_j)`` and, with as many zeros as poles, ``d`` is ``N``'s
    leading coefficient times ``prod(-p_j)``: no polynomial is formed and no zero is computed.  Partial
    fractions need distinct poles: a repeated one (a pair at exactly ``zeta = 1``, two equal factors) is
    split first (:func:`split_repeated`).
    """
    poles = split_repeated(form_poles(form, theta))
    num = np.ones(poles.size, dtype=complex)
    for _, value, _ in _zero_factors(form, theta, poles):
        num *= value
    # 1 - p_i / p_j as (p_j - p_i) / p_j: the difference of two close poles is exact, so a split pair's
    # residues stay accurate to rounding and cancel as they should
    ratio = (poles[None, :] - poles[:, None]) / poles[None, :]
    np.fill_diagonal(ratio, 1.0)
    res = -poles * num / np.prod(ratio, axis=1)
    d = complex(_leading(form, theta) * np.prod(-poles)) if form.nz == form.np_ else 0j
    return poles, res, d


def root_jacobian(form: RationalForm, theta: np.ndarray) -> np.ndarray:
    """``d(poles, residues, d) / d theta``, shape (2 n + 1, size): the zeros' columns exact (the residues are
    linear in each zero factor), the poles' by central differences of :func:`partial_fractions`."""
    poles, res, d = partial_fractions(form, theta)
    n = poles.size
    dpar = np.zeros((2 * n + 1, theta.size), dtype=complex)
    for k in range(form.np_):
        step = ROOT_STEP * max(abs(theta[k]), 1.0)
        up, down = theta.copy(), theta.copy()
        up[k] += step
        down[k] -= step
        pu, ru, du = partial_fractions(form, up)
        pd, rd, dd = partial_fractions(form, down)
        dpar[:, k] = np.concatenate([pu - pd, ru - rd, [du - dd]]) / (2.0 * step)
    for idx, value, parts in _zero_factors(form, theta, poles):
        for k, part in zip(idx, parts):
            dpar[n:2 * n, k] = res * part / value
        if form.nz == form.np_:                       # d = lead prod(-p): linear in the top coefficient
            dpar[2 * n, idx[-1]] = _leading(form, theta, skip=idx[-1]) * np.prod(-poles)
    return dpar


class SampledModel:
    """The sampled response on fixed frequencies (rad/s) for a sample time: values and Jacobian.

    Parameters
    ----------
    omega : ndarray, shape (M,)
        Frequencies in rad/s, up to the Nyquist frequency.
    sample_time_s : float
    """

    def __init__(self, omega: np.ndarray, sample_time_s: float):
        self.omega = np.asarray(omega, dtype=float)
        self.ts = float(sample_time_s)
        self.zinv = np.exp(-1j * self.omega * self.ts)

    def _terms(self, poles: np.ndarray, frac: float):
        """``g_i`` (M, n) and the pieces of its derivatives."""
        pt = poles * self.ts
        lam = np.exp(pt)
        em_a = cexpm1(pt * (1.0 - frac))                  # alpha - 1
        alpha = em_a + 1.0
        em_f = cexpm1(pt * frac)                          # alpha (e^(p f T) - 1) = lambda - alpha
        zi = self.zinv[:, None]
        # 1 - lambda z^-1 as it stands: its rounding is eps / |1 - lambda z^-1|, 1e-12 for a pole at 0.1 Hz
        # sampled at 20 kHz (an expm1 here was a third of the fit's time)
        q = 1.0 - lam[None, :] * zi
        num = em_a[None, :] + zi * (alpha * em_f)[None, :]
        g = num / (poles[None, :] * q)
        return g, q, lam, alpha, zi

    def response(self, form: RationalForm, theta: np.ndarray, gain: float, delay_s: float) -> np.ndarray:
        """``K H(e^(j w T))`` of the module docstring at every frequency."""
        poles, res, d = partial_fractions(form, theta)
        m, frac = split_delay(delay_s, self.ts)
        g, *_ = self._terms(poles, frac)
        return gain * self.zinv ** (m + 1) * (d + g @ res)

    def jacobian(self, form: RationalForm, theta: np.ndarray, gain: float, delay_s: float
                 ) -> tuple[np.ndarray, np.ndarray]:
        """``(H, dH/d[theta, K, delay_s])``: the response and its complex Jacobian, shape (M,), (M, size + 2)."""
        poles, res, d = partial_fractions(form, theta)
        m, frac = split_delay(delay_s, self.ts)
        g, q, lam, alpha, zi = self._terms(poles, frac)
        ts = self.ts
        shift = self.zinv ** (m + 1)
        inner = d + g @ res
        h = gain * shift * inner
        jac = np.empty((h.size, theta.size + 2), dtype=complex)
        jac[:, -2] = shift * inner
        jac[:, -1] = gain * shift * ((-ts * alpha[None, :] * (1.0 - zi) / q) @ res) / ts
        if _closest_poles(poles) < CLOSE_POLES:
            # near a repeated pole the residues are of size 1 / gap and move faster than any step can follow,
            # while the response itself is smooth in the parameters
            for k in range(theta.size):
                step = RESPONSE_STEP * max(abs(theta[k]), 1.0)
                up, down = theta.copy(), theta.copy()
                up[k] += step
                down[k] -= step
                jac[:, k] = (self.response(form, up, gain, delay_s) - self.response(form, down, gain, delay_s)) / (2 * step)
            return h, jac
        # dg/dp = dN/dp / (p Q) - g / p + g T lambda z^-1 / Q
        dnum = (1.0 - frac) * ts * alpha[None, :] * (1.0 - zi) + zi * (ts * lam)[None, :]
        dg_dp = dnum / (poles[None, :] * q) - g / poles[None, :] + g * (ts * lam)[None, :] * zi / q
        dpar = root_jacobian(form, theta)
        a = np.hstack([dg_dp * res[None, :], g, np.ones((g.shape[0], 1))])
        jac[:, : theta.size] = (gain * shift)[:, None] * (a @ dpar)
        return h, jac


class SampledFit:
    """Residual and Jacobian of ``w (G / H - 1)`` for the sampled model, in the refinement's interface.

    The same interface as the continuous model's (:class:`~piezo_ident.identify.dynamics.frf_refine._Continuous`):
    ``x = [theta, K / k_unit, delay_s / delay_unit]``, ``d`` the data with the pass's weights.
    """

    def __init__(self, data):
        self.data = data
        self.model = SampledModel(data.omega, data.sample_time_s)

    def residual(self, form, k_unit, x, d):
        g = self.model.response(form, x[:-2], x[-2] * k_unit, x[-1] * d.delay_unit)
        r = d.weight * (g / d.h - 1.0)
        return np.concatenate([r.real, r.imag])

    def jacobian(self, form, k_unit, x, d, base=None):
        _, jac = self.model.jacobian(form, x[:-2], x[-2] * k_unit, x[-1] * d.delay_unit)
        jac[:, -2] *= k_unit
        jac[:, -1] *= d.delay_unit
        jac *= (d.weight / d.h)[:, None]
        return np.vstack([jac.real, jac.imag])


#: the search and the start use the points below this fraction of the sample rate, where D(s) shows through the ZOH
START_FRACTION = 0.3
#: fewer points than this below START_FRACTION: the start uses every point
MIN_START_POINTS = 20


def start_points(frequency_hz: np.ndarray, response: np.ndarray, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The points of the start (a mask) and the response there with the ZOH's own distortion taken out.

    The ZOH and the sampler make ``H(e^(jwT)) = sum_k G(j w_k) (1 - e^(-j w_k T)) / (j w_k T)``, ``w_k = w + 2 pi k /
    T``; its ``k = 0`` term is ``G(jw) e^(-jwT/2) sinc(wT/2)``: dividing by ``e^(-jwT/2) sinc(wT/2)`` leaves
    ``G(jw)`` and the aliases, small below 0.3 times the sample rate for a response that falls beyond its modes.
    """
    f = np.asarray(frequency_hz, dtype=float)
    keep = f <= START_FRACTION / sample_time_s
    if np.count_nonzero(keep) < MIN_START_POINTS:
        keep = np.ones(f.size, dtype=bool)
    x = np.pi * f[keep] * sample_time_s                       # w T / 2
    corrected = np.asarray(response)[keep] * np.exp(1j * x) / np.sinc(x / np.pi)
    return keep, corrected
