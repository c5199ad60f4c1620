"""The compiled play bank of the fit: operator outputs and their derivatives, seen through D(s).

For every operator ``i`` the kernel tracks the state ``p_i`` (paper eq. 1, one
step by :func:`piezo_ident.models.play.play`), its derivative with respect to
the radius ``r_i`` and with respect to the initial-state parameter ``u_prev``
(see :func:`initial_state`).  When the axis dynamics are known the three
signals pass through the sampled sensor model ``Dynamics.sensor_tf`` (at rest
at their values before the first sample), so the regressors stay linear in
the weights.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from piezo_ident.errors import ModelError
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.models.play import play


@njit(cache=True, nogil=True)
def _fit_one(u, r, p0, dr0, dq0, fb, fa, zi_unit, rows, phi, d_r, d_q, i):
    """One operator of :func:`fit_bank` (operator-major: its filter states stay in registers)."""
    m = fa.shape[0] - 1
    s, sr, sq = p0, dr0, dq0
    # filter states, at rest at the values before the first sample (orders up to 3 in scalars)
    zp0 = zi_unit[0] * s if m > 0 else 0.0
    zr0 = zi_unit[0] * sr if m > 0 else 0.0
    zq0 = zi_unit[0] * sq if m > 0 else 0.0
    zp1 = zi_unit[1] * s if m > 1 else 0.0
    zr1 = zi_unit[1] * sr if m > 1 else 0.0
    zq1 = zi_unit[1] * sq if m > 1 else 0.0
    zp2 = zi_unit[2] * s if m > 2 else 0.0
    zr2 = zi_unit[2] * sr if m > 2 else 0.0
    zq2 = zi_unit[2] * sq if m > 2 else 0.0
    b0 = fb[0]
    b1 = fb[1] if m > 0 else 0.0
    b2 = fb[2] if m > 1 else 0.0
    b3 = fb[3] if m > 2 else 0.0
    a1 = fa[1] if m > 0 else 0.0
    a2 = fa[2] if m > 1 else 0.0
    a3 = fa[3] if m > 2 else 0.0
    nxt = 0
    n_rows = rows.shape[0]
    for k in range(u.shape[0]):
        if nxt >= n_rows:
            break
        new = play(u[k], r, s)
        # the side that clamped, from the returned value: pushed up to u - r (d/dr = -1) or down to
        # u + r (d/dr = +1); either way the state no longer depends on the initial state
        if new > s:
            sr = -1.0
            sq = 0.0
        elif new < s:
            sr = 1.0
            sq = 0.0
        s = new
        if m == 0:
            yp, yr, yq = s, sr, sq
        else:
            yp = b0 * s + zp0
            yr = b0 * sr + zr0
            yq = b0 * sq + zq0
            zp0 = b1 * s + zp1 - a1 * yp
            zr0 = b1 * sr + zr1 - a1 * yr
            zq0 = b1 * sq + zq1 - a1 * yq
            zp1 = b2 * s + zp2 - a2 * yp
            zr1 = b2 * sr + zr2 - a2 * yr
            zq1 = b2 * sq + zq2 - a2 * yq
            zp2 = b3 * s - a3 * yp
            zr2 = b3 * sr - a3 * yr
            zq2 = b3 * sq - a3 * yq
            # states decaying towards 0 (d_q after the first clamp) would become subnormal
            # numbers, which are about 100x slower: flush them to zero
            if abs(zq0) < 1e-150:
                zq0 = 0.0
            if abs(zq1) < 1e-150:
                zq1 = 0.0
            if abs(zq2) < 1e-150:
                zq2 = 0.0
            if abs(zp0) < 1e-150:
                zp0 = 0.0
            if abs(zp1) < 1e-150:
                zp1 = 0.0
            if abs(zp2) < 1e-150:
                zp2 = 0.0
        if rows[nxt] == k:
            phi[nxt, i] = yp
            d_r[nxt, i] = yr
            d_q[nxt, i] = yq
            nxt += 1


@njit(cache=True, nogil=True, parallel=True)
def fit_bank(u, radii, p0, dr0, dq0, fb, fa, zi_unit, rows, phi, d_r, d_q):
    """Play bank with derivatives, optionally filtered by an IIR (order <= 3), sampled at ``rows``.

    For operator i the state p_i, its derivative wrt r_i (``d_r``) and wrt the
    initial-state parameter u_prev (``d_q``) are tracked.  When ``fa`` has more
    than one coefficient, the three signals pass through the filter ``fb/fa``
    (direct form II transposed, ``fb`` and ``fa`` of equal length, started at
    rest at the values before the first sample).  Only the rows listed
    (ascending) in ``rows`` are written.
    """
    for i in prange(radii.shape[0]):
        _fit_one(u, radii[i], p0[i], dr0[i], dq0[i], fb, fa, zi_unit, rows, phi, d_r, d_q, i)


def sensor_filter(dynamics, sample_time_s: float):
    """``(b, a, zi_unit)`` of the sampled D, or an identity filter when ``dynamics`` is None.

    Parameters
    ----------
    dynamics : Dynamics or None
    sample_time_s : float
        Sample time in s.

    Returns
    -------
    b, a : numpy.ndarray, shape (m+1,)
        The strictly causal sensor model in powers of z^-1 (equal lengths).
    zi_unit : numpy.ndarray, shape (m,)
        The filter state at rest at a unit input (``scipy.signal.lfilter_zi``).

    Raises
    ------
    ModelError
        When D(s) has more than 3 poles.
    """
    if dynamics is None:
        return np.array([1.0]), np.array([1.0]), np.zeros(1)
    from scipy.signal import lfilter_zi

    b, a = dynamics.sensor_tf(sample_time_s)
    m = max(b.size, a.size)
    if m > 4:
        raise ModelError(f"D(s) of order {m - 1} is not supported by the fit (at most 3 poles)")
    b = np.concatenate([b, np.zeros(m - b.size)])
    a = np.concatenate([a, np.zeros(m - a.size)])
    return b, a, np.ascontiguousarray(lfilter_zi(b, a), dtype=np.float64)


def initial_state(u0: float, radii: np.ndarray, u_prev: float):
    """States after a monotone move from ``u_prev`` to ``u0`` and their derivatives (wrt r_i, u_prev).

    Returns
    -------
    z0, dr, dq : numpy.ndarray, shape (n,)
        ``clip(u_prev, u0 - r, u0 + r)`` and its derivatives.
    """
    lo, hi = u0 - radii, u0 + radii
    z0 = np.clip(u_prev, lo, hi)
    dr = np.where(u_prev < lo, -1.0, np.where(u_prev > hi, 1.0, 0.0))
    dq = np.where((u_prev >= lo) & (u_prev <= hi) & (radii > 0), 1.0, 0.0)
    return z0, dr, dq


def sample_rows(n_samples: int, first: int, max_delay: int, max_rows: int,
                mask: np.ndarray | None = None) -> np.ndarray:
    """At most ``max_rows`` evenly spaced rows of ``first .. n_samples - max_delay`` (inside ``mask``)."""
    rows = np.arange(first, n_samples - max_delay)
    if mask is not None:
        rows = rows[mask[rows]]
    step = max(1, int(np.ceil(rows.size / max_rows)))
    return np.ascontiguousarray(rows[::step], dtype=np.int64)


def regressors(u: np.ndarray, radii: np.ndarray, u_prev: float, filt, rows: np.ndarray):
    """The play regressors ``phi`` and their derivatives ``d_r``, ``d_q`` at ``rows``, each (rows, n)."""
    z0, dr0, dq0 = initial_state(float(u[0]), radii, u_prev)
    n = radii.size
    phi = np.empty((rows.size, n))
    d_r = np.empty((rows.size, n))
    d_q = np.empty((rows.size, n))
    b, a, zi = filt
    fit_bank(u, radii, z0, dr0, dq0, b, a, zi, rows, phi, d_r, d_q)
    return phi, d_r, d_q


def filter_output(h: np.ndarray, rest: float, filt) -> np.ndarray:
    """The hysteresis output ``h`` seen through the sensor filter (at rest at ``rest`` before the start)."""
    b, a, zi = filt
    if a.size == 1:
        return h
    from scipy.signal import lfilter

    return lfilter(b, a, h, zi=zi * rest)[0]


def model_output(model: PIModel, u_v, sample_time_s: float | None = None, dynamics=None) -> np.ndarray:
    """Predicted measured output: the PI model, then D(s) when given (at rest before the first sample).

    Parameters
    ----------
    model : PIModel
    u_v : array_like, shape (N,)
        Input voltage in V.
    sample_time_s : float, optional
        Needed with ``dynamics``.
    dynamics : Dynamics, optional

    Returns
    -------
    numpy.ndarray, shape (N,)
        Output in µm.
    """
    h = model.output(u_v)
    if dynamics is None:
        return h
    rest = model.offset + float(model.weights @ model.initial_state)
    return filter_output(h, rest, sensor_filter(dynamics, float(sample_time_s)))
