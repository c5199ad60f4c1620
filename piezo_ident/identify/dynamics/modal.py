"""The exact ZOH-sampled response of ``K D(s) exp(-s delay)`` as a sum of first-order modal sections, compiled.

A direct-form transfer function ``b(z^-1) / a(z^-1)`` of a dozen poles sampled at tens of kHz is too
ill-conditioned to filter with (the poles of its rounded coefficients are not those of the model: a slow,
lightly damped mode moves, or leaves the unit circle).  The broadband fit therefore simulates the model in its
partial fractions::

    K D(s) = sum_i r_i / (s - p_i) + d,     r_i = -K p_i prod_j (1 - p_i / z_j) / prod_(j != i) (1 - p_i / p_j)

(products of root differences, no polynomial; ``d = K prod_j p_j / z_j`` when there are as many zeros as
poles, else 0).  Each pole is one complex state sampled exactly with a zero-order hold, the input delayed by
``delay = (m + f) T`` (:func:`~piezo_ident.models.sampling.split_delay`) and the sensor read before the new
input (the convention of :mod:`piezo_ident.models.sampling`)::

    s_(k+1) = e^(pT) s_k + g0 w_k + g1 w_(k-1),    y_k = sum_i Re(c_i s_i,k) + d w_(k-1),    w_k = u_(k-m)
    g0 = (e^(p(1-f)T) - 1) / p,    g1 = e^(p(1-f)T) (e^(pfT) - 1) / p

with ``c = 2 r`` for the upper pole of a conjugate pair (its partner not simulated) and ``c = r`` for a real
pole; ``e^x - 1`` is formed without cancellation for slow poles.  The free response of an initial state is
``Re(e^(pTk))``, ``Im(e^(pTk))`` per pair and ``e^(pTk)`` per real pole: the modal initial state.
:func:`modal_outputs` runs many parameter vectors (a finite-difference Jacobian's) in one compiled call.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from piezo_ident.models.sampling import split_delay


def cexpm1(x: np.ndarray) -> np.ndarray:
    """``e^x - 1`` of complex ``x`` without cancellation for small ``|x|``."""
    x = np.asarray(x, dtype=complex)
    a, b = x.real, x.imag
    return (np.expm1(a) * np.cos(b) - 2.0 * np.sin(0.5 * b) ** 2) + 1j * np.exp(a) * np.sin(b)


def modal_terms(zeros, poles, gain: float, delay_s: float, sample_time_s: float):
    """The sections of :func:`modal_outputs` for one model: ``(lam, g0, g1, c, d, m)``.

    Parameters
    ----------
    zeros, poles : array_like of complex
        Conjugate-closed roots of D(s) (D(0) = 1), the poles distinct and stable.
    gain : float
        K.
    delay_s, sample_time_s : float

    Returns
    -------
    lam, g0, g1, c : ndarray of complex, shape (n_sections,)
        One section per real pole and per upper pole of a pair (pairs first, in the order given).
    d : float
        The direct term.
    m : int
        The whole samples of the delay.
    """
    z = np.asarray(zeros, dtype=complex)
    p = np.asarray(poles, dtype=complex)
    ts = float(sample_time_s)
    m, f = split_delay(delay_s, ts)
    keep = np.flatnonzero(p.imag >= 0)
    sec = p[keep]
    res = np.empty(sec.size, dtype=complex)
    with np.errstate(all="ignore"):
        for k, i in enumerate(keep):
            pi = p[i]
            res[k] = -gain * pi * np.prod(1.0 - pi / z) / np.prod(1.0 - pi / np.delete(p, i))
    c = np.where(sec.imag > 0, 2.0 * res, res)
    lam = np.exp(sec * ts)
    late = np.exp(sec * (1.0 - f) * ts)
    g0 = cexpm1(sec * (1.0 - f) * ts) / sec
    g1 = late * cexpm1(sec * f * ts) / sec if f > 0 else np.zeros(sec.size, dtype=complex)
    d = float(gain * np.real(np.prod(p / z))) if z.size == p.size and z.size else 0.0
    return lam, g0, g1, c, d, int(m)


@njit(cache=True, nogil=True)
def modal_outputs(lam, g0, g1, c, d, shift, init, w):
    """Responses of many models to one input: ``out[r, k]`` (module docstring), the free response included.

    ``lam, g0, g1, c, init``: shape (rows, sections), complex (unused sections of a row: ``c = init = 0``);
    ``d``, ``shift``: shape (rows,); ``w``: the input, shape (N,).  Row ``r`` is
    ``sum_i Re(c_i s_i,k + f_i,k) + d w_(k-1)`` with ``s`` the forced states (from rest) and
    ``f_i,k = lam_i^k init_i`` the free response.
    """
    rows, n_sec = lam.shape
    n = w.size
    out = np.zeros((rows, n))
    for r in range(rows):
        s = np.zeros(n_sec, dtype=np.complex128)
        f = init[r].copy()
        m = shift[r]
        w_prev = 0.0
        for k in range(n):
            acc = 0.0
            for i in range(n_sec):
                acc += c[r, i].real * s[i].real - c[r, i].imag * s[i].imag + f[i].real
            out[r, k] = acc + d[r] * w_prev
            wk = w[k - m] if k >= m else 0.0
            for i in range(n_sec):
                s[i] = lam[r, i] * s[i] + g0[r, i] * wk + g1[r, i] * w_prev
                f[i] = lam[r, i] * f[i]
            w_prev = wk
    return out


@njit(cache=True, nogil=True)
def free_columns(lam, n_rows):
    """The free response of the modal initial state, shape (n_rows, n_states): ``Re, Im`` of ``lam^k`` per pair
    (``Im lam != 0``), ``lam^k`` per real pole (``init = a - j b`` of :func:`modal_outputs` gives
    ``a Re + b Im``)."""
    n_col = 0
    for q in lam:
        n_col += 2 if q.imag != 0 else 1
    out = np.zeros((n_rows, n_col))
    col = 0
    for q in lam:
        pw = 1.0 + 0j
        pair = q.imag != 0
        for k in range(n_rows):
            out[k, col] = pw.real
            if pair:
                out[k, col + 1] = pw.imag
            pw = pw * q
        col += 2 if pair else 1
    return out


def initial_state(lam: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """``init`` of :func:`modal_outputs` for the coefficients of the :func:`free_columns`."""
    out = np.zeros(lam.size, dtype=complex)
    k = 0
    for i, q in enumerate(lam):
        if q.imag != 0:
            out[i] = coef[k] - 1j * coef[k + 1]
            k += 2
        else:
            out[i] = coef[k]
            k += 1
    return out


def modal_response(zeros, poles, gain: float, delay_s: float, sample_time_s: float, u) -> np.ndarray:
    """The response from rest of ``K D(s) exp(-s delay)`` (exact ZOH, sensor convention) to the samples ``u``."""
    lam, g0, g1, c, d, m = modal_terms(zeros, poles, gain, delay_s, sample_time_s)
    w = np.ascontiguousarray(u, dtype=float)
    return modal_outputs(lam[None, :], g0[None, :], g1[None, :], c[None, :], np.array([d]),
                         np.array([m], dtype=np.int64), np.zeros((1, lam.size), dtype=complex), w)[0]
