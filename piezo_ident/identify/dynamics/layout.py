"""The parametrisation of D(s): parameter vector <-> zeros, poles, levels and step amplitudes.

One model form for every kind of data (paper eq. 7-8)::

    D(s) = n(x) / d(x),  x = s / omega_ref,
    n(x) = 1 + c_1 x + ... + c_m x^m                  (any sign: non-minimum-phase zeros allowed)
    d(x) = prod_quadratic (1 + e^(ta - tb) x + e^(-tb) x^2) * [1 + e^(-t) x]

i.e. quadratic factors ``s^2 + a1 s + a0`` with ``a1 = omega_ref e^ta > 0``
and ``a0 = omega_ref^2 e^tb > 0`` (stable; real or complex pairs, and the
optimiser moves freely between them), plus one real pole ``-omega_ref e^t``
for an odd number of poles.  Since ``n(0) = d(0) = 1``, D(0) = 1 exactly, and
``m <= n`` keeps D(s) proper.  The static gain K is not a parameter of D: the
data's own linear parameters (here each step's amplitude ``alpha_j = K_j dU_j``
and each record's level) follow the dynamic ones in the vector.

The sensor sees D(s) sampled with a ZOH input and read *before* the new input
(``b[0] = 0``; the same model as :meth:`piezo_ident.models.dynamics.Dynamics.sensor_tf`),
computed in the inner loop by :func:`sensor_tf_x` in the scaled variable ``x``.
"""

from __future__ import annotations

import numpy as np
from numba import njit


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
    """

    def __init__(self, n_zeros: int, n_poles: int, omega_ref: float, n_records: int, n_steps: int):
        self.nz, self.np_ = n_zeros, n_poles
        self.n_quad, self.n_lin = n_poles // 2, n_poles % 2
        self.omega = float(omega_ref)
        self.n_records, self.n_steps = n_records, n_steps
        self.n_dyn = n_poles + n_zeros
        self.size = self.n_dyn + n_records + n_steps
        self.lo_den = np.full(n_poles, -np.inf)     # pole-parameter range, enforced by clipping
        self.hi_den = np.full(n_poles, np.inf)

    # slices of the parameter vector
    @property
    def den_slice(self):
        return slice(0, self.np_)

    @property
    def num_slice(self):
        return slice(self.np_, self.n_dyn)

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
        return lo, hi

    def den_x(self, td: np.ndarray) -> np.ndarray:
        """d(x), descending powers of x, d(0) = 1."""
        d = np.array([1.0])
        for q in range(self.n_quad):
            ta, tb = td[2 * q], td[2 * q + 1]
            d = np.polymul(d, [np.exp(-tb), np.exp(ta - tb), 1.0])
        if self.n_lin:
            d = np.polymul(d, [np.exp(-td[-1]), 1.0])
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
        """The sampled sensor model ``(b, a)`` of D for these parameters."""
        td = np.clip(theta[self.den_slice], self.lo_den, self.hi_den)
        return sensor_tf_x(self.num_x(theta[self.num_slice]), self.den_x(td), self.omega, sample_time_s,
                           self.poles(td))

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


@njit(cache=True, nogil=True)
def expm_small(m):
    """exp(m) for a small dense matrix: Taylor series of order 18 after scaling to norm 1/4, then squaring.

    Compiled and free of LAPACK calls: a BLAS-threaded matrix exponential of a 4x4 matrix
    costs milliseconds on a loaded machine, this one microseconds.
    """
    n = m.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(m[i, j])
        norm = max(norm, row)
    squarings = 0
    if norm > 0.25:
        squarings = int(np.ceil(np.log2(norm / 0.25)))
    a = m / (2.0 ** squarings)
    e = np.eye(n)
    term = np.eye(n)
    for k in range(1, 19):
        term = (term @ a) / k
        e = e + term
    for _ in range(squarings):
        e = e @ e
    return e


def sensor_tf_x(num_x: np.ndarray, den_x: np.ndarray, omega: float, sample_time_s: float,
                poles: np.ndarray | None = None):
    """Sensor model ``(b, a)`` of ``n(x)/d(x)``, ``x = s/omega`` (same as :func:`piezo_ident.models.dynamics.sensor_tf_coefficients`).

    The controllable canonical form in the scaled variable keeps the matrix
    exponential well conditioned; ``a = prod(1 - exp(p T) z^-1)`` and
    ``b = (a * h)[:n + 2]`` from the first ``n + 2`` samples ``h`` of the
    sensor's impulse response, exactly.
    """
    den = np.asarray(den_x, float) / den_x[0]
    num = np.asarray(num_x, float) / den_x[0]
    n = den.size - 1
    num = np.concatenate([np.zeros(n + 1 - num.size), num])
    d_ff = num[0]
    c = num[1:] - d_ff * den[1:]
    m = np.zeros((n + 1, n + 1))
    m[0, :n] = -den[1:]
    m[1:n, : n - 1] += np.eye(n - 1)
    m[0, n] = 1.0
    e = expm_small(m * (omega * sample_time_s))
    phi, gam = e[:n, :n], e[:n, n]
    h = np.zeros(n + 2)
    x = gam.copy()
    h[1] = float(np.sum(c * x)) + d_ff
    for k in range(2, n + 2):
        x = phi @ x
        h[k] = float(np.sum(c * x))
    if poles is None:
        poles = np.roots(den) * omega
    a = np.real(np.poly(np.exp(np.asarray(poles) * sample_time_s)))
    b = np.convolve(a, h)[: n + 2]
    b[0] = 0.0
    return b, a
