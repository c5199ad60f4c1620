"""The parametrisation of D(s): parameter vector <-> zeros, poles, levels and step amplitudes.

One model form for every kind of data (paper eq. 7-8)::

    D(s) = n(x) / d(x),  x = s / omega_ref,
    n(x) = 1 + c_1 x + ... + c_m x^m                  (any sign: non-minimum-phase zeros allowed)
    d(x) = prod_quadratic (1 + e^(ta - tb) x + e^(-tb) x^2) * [1 + e^(-t) x]

i.e. quadratic factors ``s^2 + a1 s + a0`` with ``a1 = omega_ref e^ta > 0``
and ``a0 = omega_ref^2 e^tb > 0`` (stable; real or complex pairs, and the
optimiser moves freely between them), plus one real pole ``-omega_ref e^t``
for an odd number of poles.  Since ``n(0) = d(0) = 1``, D(0) = 1 exactly, and
``m <= n`` keeps D(s) proper.  An input delay, when fitted, is one more dynamic
parameter (in samples, kept in ``[0, max_delay_samples]``).  The static gain K is
not a parameter of D: the data's own linear parameters (here each step's amplitude
``alpha_j = K_j dU_j`` and each record's level) follow the dynamic ones in the vector.

The sensor sees D(s) sampled with a ZOH input and read *before* the new input
(``b[0] = 0``; the same model as :meth:`piezo_ident.models.dynamics.Dynamics.sensor_tf`),
computed in the inner loop by :func:`sensor_tf_x` in the scaled variable ``x``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from piezo_ident.models.sampling import canonical_realisation, split_delay, zoh_kernel, zoh_sensor_tf_ss


class Layout:
    """Map between the parameter vector and D(s), baselines and step amplitudes.

    Parameters
    ----------
    n_zeros, n_poles : int
        Orders of D(s).
    omega_ref : float
        The scale ``omega_ref`` of ``x = s / omega_ref`` in rad/s.
    n_records, n_steps : int
        Levels (one per record) and step amplitudes (one per step) after the dynamic parameters.
    max_delay_samples : float, optional
        Fit an input delay in ``[0, max_delay_samples]`` samples (None: no delay parameter).
    """

    def __init__(self, n_zeros: int, n_poles: int, omega_ref: float, n_records: int, n_steps: int,
                 max_delay_samples: float | None = None):
        if not 0 <= n_zeros <= n_poles:
            raise ValueError(f"a layout needs 0 <= zeros <= poles (D(s) proper), not {n_zeros} zeros and {n_poles} poles")
        self.nz, self.np_ = n_zeros, n_poles
        self.n_quad, self.n_lin = n_poles // 2, n_poles % 2
        self.omega = float(omega_ref)
        self.n_records, self.n_steps = n_records, n_steps
        self.n_delay = 0 if max_delay_samples is None else 1
        self.max_delay = float(max_delay_samples or 0.0)
        self.n_dyn = n_poles + n_zeros + self.n_delay
        self.size = self.n_dyn + n_records + n_steps
        self.lo_den = np.full(n_poles, -np.inf)     # pole-parameter range, enforced by clipping
        self.hi_den = np.full(n_poles, np.inf)

    # slices of the parameter vector
    @property
    def den_slice(self):
        return slice(0, self.np_)

    @property
    def num_slice(self):
        return slice(self.np_, self.np_ + self.nz)

    @property
    def delay_slice(self):
        return slice(self.np_ + self.nz, self.n_dyn)

    def delay_samples(self, theta: np.ndarray) -> float:
        """The input delay in samples (0 without a delay parameter), folded into ``[0, max_delay]``.

        The parameter is reflected at both ends (a triangle wave) rather than clipped: a clipped value
        would leave the unconstrained optimiser a flat cost beyond the bound, where it stops; reflected,
        the cost rises again and the optimum may sit exactly at a bound (no delay).
        """
        if not self.n_delay:
            return 0.0
        span = self.max_delay
        x = abs(float(theta[self.np_ + self.nz]))
        if span <= 0.0:
            return 0.0
        x = x % (2.0 * span)
        return 2.0 * span - x if x > span else x

    @property
    def y0_slice(self):
        return slice(self.n_dyn, self.n_dyn + self.n_records)

    @property
    def alpha_slice(self):
        return slice(self.n_dyn + self.n_records, self.size)

    def bounds(self, omega_lo: float, omega_hi: float) -> tuple[np.ndarray, np.ndarray]:
        """Range ``(lo, hi)`` of every parameter for poles between ``omega_lo`` and ``omega_hi`` rad/s."""
        lo = np.full(self.size, -np.inf)
        hi = np.full(self.size, np.inf)
        w = self.omega
        for q in range(self.n_quad):
            lo[2 * q], hi[2 * q] = np.log(1e-3 * omega_lo / w), np.log(2 * omega_hi / w)
            lo[2 * q + 1], hi[2 * q + 1] = 2 * np.log(omega_lo / w), 2 * np.log(omega_hi / w)
        if self.n_lin:
            lo[self.np_ - 1], hi[self.np_ - 1] = np.log(omega_lo / w), np.log(omega_hi / w)
        if self.n_delay:
            lo[self.np_ + self.nz], hi[self.np_ + self.nz] = 0.0, self.max_delay
        return lo, hi

    def den_x(self, td: np.ndarray) -> np.ndarray:
        """d(x), descending powers of x, d(0) = 1."""
        d = np.array([1.0])
        for q in range(self.n_quad):
            ta, tb = td[2 * q], td[2 * q + 1]
            d = np.convolve(d, [np.exp(-tb), np.exp(ta - tb), 1.0])
        if self.n_lin:
            d = np.convolve(d, [np.exp(-td[-1]), 1.0])
        return d

    def num_x(self, c: np.ndarray) -> np.ndarray:
        """n(x), descending powers of x, n(0) = 1."""
        return np.concatenate([np.asarray(c, float)[::-1], [1.0]])

    def x_to_s(self, p: np.ndarray) -> np.ndarray:
        m = p.size - 1
        return p * self.omega ** -np.arange(m, -1, -1, dtype=float)

    def tf_s(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` in descending powers of s, den monic."""
        den = self.x_to_s(self.den_x(theta[self.den_slice]))
        num = self.x_to_s(self.num_x(theta[self.num_slice]))
        return num / den[0], den / den[0]

    def sensor_tf(self, theta: np.ndarray, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The sampled sensor model ``(b, a)`` of D for these parameters.

        In one compiled call (:func:`layout_sensor_tf`: the fits ask for it at every point of every finite
        difference); :meth:`sensor_tf_steps` is the same computation step by step (the same to rounding).
        """
        m, frac = split_delay(self.delay_samples(theta) * sample_time_s, sample_time_s)
        theta = np.asarray(theta, dtype=float)
        return layout_sensor_tf(theta[self.num_slice], theta[self.den_slice], self.lo_den, self.hi_den, self.n_quad,
                                self.n_lin, self.omega, float(sample_time_s), m, frac)

    def sensor_tf_steps(self, theta: np.ndarray, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`sensor_tf` through :meth:`den_x`, :meth:`poles` and :func:`sensor_tf_x` (what it compiles)."""
        td = np.clip(theta[self.den_slice], self.lo_den, self.hi_den)
        return sensor_tf_x(self.num_x(theta[self.num_slice]), self.den_x(td), self.omega, sample_time_s,
                           self.poles(td), self.delay_samples(theta) * sample_time_s)

    def zeros(self, c: np.ndarray) -> np.ndarray:
        """The zeros of D in rad/s (conjugate pairs exact) for the numerator parameters ``c``."""
        return clean_roots(np.roots(self.num_x(c)) * self.omega) if self.nz else np.zeros(0, complex)

    def poles(self, td: np.ndarray) -> np.ndarray:
        """The poles of D in rad/s for the denominator parameters ``td``."""
        out = []
        for q in range(self.n_quad):
            a1 = self.omega * np.exp(td[2 * q])
            a0 = self.omega**2 * np.exp(td[2 * q + 1])
            disc = a1 * a1 - 4.0 * a0
            if disc >= 0:
                sq = np.sqrt(disc)
                # numerically stable pair: the large one from the formula, the small one from a0
                big = -(a1 + sq) / 2.0
                out += [complex(big), complex(a0 / big)]
            else:
                im = np.sqrt(-disc) / 2.0
                out += [complex(-a1 / 2.0, im), complex(-a1 / 2.0, -im)]
        if self.n_lin:
            out.append(complex(-self.omega * np.exp(td[-1])))
        return np.array(out, dtype=complex)

    def theta_den_from_poles(self, poles) -> np.ndarray | None:
        """Parameters of d for the given poles (conjugate-closed, stable), paired into factors."""
        p = np.asarray(poles, dtype=complex)
        if p.size != self.np_ or np.any(p.real >= 0):
            return None
        cplx = [z for z in p if z.imag > 1e-12 * abs(z)]
        reals = sorted([z.real for z in p if abs(z.imag) <= 1e-12 * abs(z)], key=abs)
        factors = [(-2.0 * z.real, abs(z) ** 2) for z in cplx]
        if len(factors) > self.n_quad:
            return None
        lin = None
        if self.n_lin:
            # leave the fastest real pole alone in the first-order factor
            if not reals:
                return None
            lin = -reals.pop()
        while len(factors) < self.n_quad:
            r1, r2 = reals.pop(0), reals.pop(0)
            factors.append((-(r1 + r2), r1 * r2))
        td = []
        for a1, a0 in factors:
            td += [np.log(a1 / self.omega), np.log(a0 / self.omega**2)]
        if lin is not None:
            td.append(np.log(lin / self.omega))
        return np.array(td, dtype=float)


def clean_roots(r: np.ndarray) -> np.ndarray:
    """Roots with their conjugate pairs made exact (``a + bj, a - bj``) and near-real ones real."""
    r = np.asarray(r, dtype=complex)
    out, used = [], np.zeros(r.size, bool)
    for i, z in enumerate(r):
        if used[i]:
            continue
        used[i] = True
        if abs(z.imag) <= 1e-9 * max(abs(z), 1e-300):
            out.append(complex(z.real))
            continue
        cands = [j for j in range(r.size) if not used[j]]
        j = min(cands, key=lambda j: abs(r[j] - z.conjugate()))
        used[j] = True
        zz = complex(z.real, abs(z.imag))
        out += [zz, zz.conjugate()]
    return np.array(out, dtype=complex)


def sensor_tf_x(num_x: np.ndarray, den_x: np.ndarray, omega: float, sample_time_s: float,
                poles: np.ndarray | None = None, delay_s: float = 0.0):
    """Sensor model ``(b, a)`` of ``n(x)/d(x) exp(-s delay_s)``, ``x = s/omega`` (as :meth:`Dynamics.sensor_tf`).

    The controllable canonical form in the scaled variable keeps the matrix exponential well
    conditioned; the sampling is the project's one ZOH (:func:`piezo_ident.models.sampling.zoh_sensor_tf_ss`:
    ``a = prod(1 - exp(p T) z^-1)`` and ``b`` from the first samples of the sensor's impulse response,
    exactly, a fractional delay included).
    """
    if poles is None:
        poles = np.roots(np.asarray(den_x, float)) * omega
    return zoh_sensor_tf_ss(*canonical_realisation(num_x, den_x, omega), poles, sample_time_s, delay_s,
                            strictly_proper=len(num_x) < len(den_x))


@njit(cache=True, nogil=True, error_model="numpy")
def layout_sensor_tf(c, td_raw, lo_den, hi_den, n_quad, n_lin, omega, ts, m, frac):
    """``(b, a)`` of :meth:`Layout.sensor_tf`, compiled: the pole parameters clipped to their range, ``d(x)`` and
    ``n(x)`` (:meth:`Layout.den_x`, :meth:`Layout.num_x`), the poles (:meth:`Layout.poles`), the controllable
    canonical realisation in x (:func:`~piezo_ident.models.sampling.canonical_realisation`) and the project's ZOH
    (:func:`~piezo_ident.models.sampling.zoh_kernel`), the delay split into ``m`` whole samples and ``frac``.
    Divisions by zero give inf or nan, as numpy's (a rejected point for the optimiser, not an exception).
    """
    npl = td_raw.size
    td = np.empty(npl)
    for i in range(npl):
        td[i] = min(max(td_raw[i], lo_den[i]), hi_den[i])
    den = np.ones(1)
    for q in range(n_quad):
        ta, tb = td[2 * q], td[2 * q + 1]
        den = _convolve(den, np.array([np.exp(-tb), np.exp(ta - tb), 1.0]))
    if n_lin:
        den = _convolve(den, np.array([np.exp(-td[npl - 1]), 1.0]))
    poles = np.empty(npl, dtype=np.complex128)
    for q in range(n_quad):
        a1 = omega * np.exp(td[2 * q])
        a0 = omega * omega * np.exp(td[2 * q + 1])
        disc = a1 * a1 - 4.0 * a0
        if disc >= 0:
            big = -(a1 + np.sqrt(disc)) / 2.0
            poles[2 * q], poles[2 * q + 1] = big, a0 / big
        else:
            im = np.sqrt(-disc) / 2.0
            poles[2 * q], poles[2 * q + 1] = complex(-a1 / 2.0, im), complex(-a1 / 2.0, -im)
    if n_lin:
        poles[npl - 1] = -omega * np.exp(td[npl - 1])
    n = npl
    if n == 0:                                  # a static path: the sensor reads the held input
        b = np.zeros(m + 2)
        b[m + 1] = 1.0
        return b, np.ones(1)
    # the canonical realisation of n(x) / d(x) (descending powers), scaled by omega
    nx = np.zeros(n + 1)
    for i in range(c.size):                     # n(x) = c_m x^m + ... + c_1 x + 1
        nx[n - 1 - i] = c[i]
    nx[n] = 1.0
    lead = den[0]
    a_c = np.zeros((n, n))
    d_ff = nx[0] / lead
    c_c = np.empty(n)
    for i in range(n):
        a_c[0, i] = -(den[i + 1] / lead)
        c_c[i] = nx[i + 1] / lead - d_ff * (den[i + 1] / lead)
    for i in range(1, n):
        a_c[i, i - 1] += 1.0
    b_c = np.zeros(n)
    b_c[0] = 1.0
    b0, a = zoh_kernel(omega * a_c, omega * b_c, c_c, d_ff, np.exp(poles * ts), ts, frac)
    if frac == 0.0 and c.size < npl:
        b0[b0.size - 1] = 0.0                   # zero in theory (strictly proper, no fractional delay)
    b = np.zeros(m + b0.size)
    b[m:] = b0
    return b, a


@njit(cache=True, nogil=True)
def _convolve(u, v):
    out = np.zeros(u.size + v.size - 1)
    for i in range(u.size):
        for j in range(v.size):
            out[i + j] += u[i] * v[j]
    return out
