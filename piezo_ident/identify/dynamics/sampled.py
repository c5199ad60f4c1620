"""The ZOH-sampled response of a :class:`~piezo_ident.identify.dynamics.rational.RationalForm`, compiled, many at once.

The sampled fits (a frequency response measured on the rig, the broadband record's start) compare the model
as its exact ZOH-sampled response and differentiate it by forward differences: one model evaluation per
parameter per Levenberg-Marquardt iteration.  :func:`sampled_ratios` evaluates the model for a stack of
parameter vectors in one compiled call, repeating the plain path's floating-point operations in their order
(:meth:`RationalForm.state_space`, :meth:`RationalForm.roots`, :func:`~piezo_ident.models.sampling.split_delay`,
:func:`~piezo_ident.models.sampling.zoh_sensor_tf_ss`, then the Horner evaluation of
:func:`~piezo_ident.identify.dynamics.rational.sampled_response`): it gives the same numbers, without the
Python of the cascade per evaluation.  Two details keep it so: the exponentials of the pole parameters
are numpy's (taken before the call, as the plain path takes them), and the squares of the frequency
scales are libm's ``pow`` (as numpy's ``x ** 2`` of a scalar is), not ``x * x``.
tests/test_dynamics_sampled_kernel.py holds it to the plain way.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from piezo_ident.identify.dynamics.rational import RationalForm, _polynomial_ratio
from piezo_ident.models.sampling import split_delay, zoh_kernel


def sampled_ratios(form: RationalForm, thetas: np.ndarray, delays_s: np.ndarray, sample_time_s: float,
                   zinv: np.ndarray) -> np.ndarray:
    """``b(zinv) / a(zinv)`` of :func:`~piezo_ident.identify.dynamics.rational.zoh_sensor_tf` for many parameter
    vectors at once, compiled.

    Row ``i`` is ``sampled_response(form, thetas[i], 1, delays_s[i], omega, T)`` for ``zinv = e^(-j omega T)``,
    the same floating-point operations in the same order (module docstring).

    Parameters
    ----------
    form : RationalForm
    thetas : ndarray, shape (k, form.size)
    delays_s : ndarray, shape (k,)
        Delays in s, ``>= 0``.
    sample_time_s : float
    zinv : ndarray of complex, shape (M,)

    Returns
    -------
    ndarray of complex, shape (k, M)
    """
    thetas = np.ascontiguousarray(np.atleast_2d(thetas), dtype=float)
    exps = np.exp(thetas[:, : form.np_])
    # the delays split by the one split_delay (not compiled in: the kernels' cache would keep an old tolerance)
    split = [split_delay(d, sample_time_s) for d in np.asarray(delays_s, dtype=float).reshape(thetas.shape[0])]
    return _sampled_ratio_rows(form.n_pq, form.n_pl, form.n_zq, form.n_zl, form.omega_ref,
                               np.ascontiguousarray(form.zero_scales, dtype=float), thetas, exps,
                               np.array([m for m, _ in split], dtype=np.int64), np.array([f for _, f in split]),
                               float(sample_time_s), np.ascontiguousarray(zinv, dtype=np.complex128), 2.0)


@njit(cache=True, nogil=True, error_model="numpy")
def _sampled_ratio_rows(n_pq, n_pl, n_zq, n_zl, omega_ref, zero_scales, thetas, exps, whole, fraction, ts, zinv,
                        two):
    """The compiled body of :func:`sampled_ratios`: state_space, roots, zoh_sensor_tf_ss as written, for the
    delays split into ``whole`` samples and the ``fraction`` of one (divisions by zero give inf or nan, as numpy's).

    ``two`` is 2.0 passed at run time: ``x ** two`` is then libm's ``pow`` as numpy's ``x ** 2`` is, where a
    constant 2 would be compiled to ``x * x`` (which differs from ``pow`` in the last bit now and then).
    """
    n = 2 * n_pq + n_pl
    n_par = thetas.shape[1]
    out = np.empty((thetas.shape[0], zinv.size), dtype=np.complex128)
    for row in range(thetas.shape[0]):
        theta, e = thetas[row], exps[row]
        a_c, b_c, c_c = np.zeros((n, n)), np.zeros(n), np.zeros(n)
        d_c = 0.0
        poles = np.zeros(n, dtype=np.complex128)
        zq_next, zl_left = 0, n_zl
        off = 0
        for q in range(n_pq + n_pl):
            pair = q < n_pq
            if pair:
                wn, zeta = omega_ref * e[2 * q], e[2 * q + 1]
                n2, n1 = 0.0, 0.0
                if zq_next < n_zq:
                    b1, b2, wq = theta[2 * n_pq + n_pl + 2 * zq_next], theta[2 * n_pq + n_pl + 2 * zq_next + 1], \
                        zero_scales[zq_next]
                    zq_next += 1
                    n1, n2 = b1 / wq, b2 / wq ** two
                elif zl_left:
                    zl_left = 0
                    n1 = theta[n_par - 1] / zero_scales[zero_scales.size - 1]
                a1 = 2.0 * zeta * wn
                a0 = wn * wn
                dd = a0 * n2
                c1, c0 = a0 * n1 - dd * a1, a0 - dd * a0
                sa = np.array([[-a1, -wn], [wn, 0.0]])
                sb = np.array([wn, 0.0])
                sc = np.array([c1 / wn, c0 / wn ** two])
                if zeta < 1.0:
                    p = complex(-zeta * wn, wn * np.sqrt(1.0 - zeta * zeta))
                    poles[off], poles[off + 1] = p, p.conjugate()
                else:
                    big = -wn * (zeta + np.sqrt(zeta * zeta - 1.0))
                    poles[off], poles[off + 1] = complex(big), complex(wn * wn / big)
                size = 2
            else:
                w = omega_ref * e[2 * n_pq]
                n1 = 0.0
                if zl_left:
                    zl_left = 0
                    n1 = theta[n_par - 1] / zero_scales[zero_scales.size - 1]
                dd = w * n1
                sa = np.array([[-w, 0.0], [0.0, 0.0]])
                sb = np.array([w, 0.0])
                sc = np.array([1.0 - dd, 0.0])
                poles[off] = complex(-omega_ref * e[2 * n_pq])
                size = 1
            # the series connection of sampling.cascade, section by section
            if off == 0:
                for i in range(size):
                    for j in range(size):
                        a_c[i, j] = sa[i, j]
                    b_c[i], c_c[i] = sb[i], sc[i]
                d_c = dd
            else:
                for i in range(size):
                    for j in range(size):
                        a_c[off + i, off + j] = sa[i, j]
                    for j in range(off):
                        a_c[off + i, j] = sb[i] * c_c[j]
                    b_c[off + i] = sb[i] * d_c
                for j in range(off):
                    c_c[j] = dd * c_c[j]
                for i in range(size):
                    c_c[off + i] = sc[i]
                d_c = dd * d_c
            off += size
        m, frac = whole[row], fraction[row]
        b, a = zoh_kernel(a_c, b_c, c_c, d_c, np.exp(poles * ts), ts, frac)
        if frac == 0.0 and n_zq * 2 + n_zl < n:
            b[b.size - 1] = 0.0
        full = np.zeros(m + b.size)
        full[m:] = b
        out[row] = _polynomial_ratio(full, a, zinv)
    return out
