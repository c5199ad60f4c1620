"""Exact zero-order-hold sampling of ``D(s) exp(-s delay_s)`` with the sensor convention: the one implementation.

Every sampled form of a linear path in the project comes from here: :meth:`Dynamics.sensor_tf` and
:meth:`Dynamics.state_space` (plant simulator, compiled closed loop, internal model of the IMC, hysteresis
fit, report figures), the step fit's inner loop (:func:`piezo_ident.identify.dynamics.layout.sensor_tf_x`)
and the frequency-response and broadband fits (:func:`piezo_ident.identify.dynamics.rational.zoh_sensor_tf`).

Convention (docs/realtime-loop.md): the input ``u_k`` is held over ``[kT, (k+1)T)``; the sensor sample ``m_k``
is read at ``t = kT`` *before* ``u_k`` is applied, i.e. the left limit ``y(kT-)``.  With an input delay
``delay_s = (m + f) T`` (``m`` whole samples, ``0 <= f < 1``) the plant sees ``u_{k-m-1}`` over the first
``f T`` of the interval ``[kT, (k+1)T)`` and ``u_{k-m}`` over the rest, so for a continuous realisation
``(A, B, C, D)``::

    x_{k+1} = Phi x_k + G0 w_k + G1 w_{k-1},     m_k = C x_k + D w_{k-1},     w_k = u_{k-m}

with ``Phi = e^(AT)``, ``G0 = int_0^((1-f)T) e^(Ar) dr B`` and ``G1 = e^(A(1-f)T) int_0^(fT) e^(Ar) dr B``
(``G1 = 0`` for ``f = 0``).  The transfer function is ``b(z^-1) / a(z^-1)`` with ``b[0] = 0`` and
``a = prod(1 - e^(p T) z^-1)`` from the poles.

The realisation is a cascade of first- and second-order sections, each 1 at s = 0 and scaled by its own
frequency (:func:`cascade_realisation`), so a slow real pole beside a kHz mode stays well conditioned;
the matrix exponential is a compiled Taylor series (:func:`expm_small`), free of threaded LAPACK calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

#: a fraction of a sample below this is no fraction (a delay read back from JSON, say)
FRACTION_TOL = 1e-9


@njit(cache=True, nogil=True)
def expm_small(m):
    """exp(m) for a small dense matrix: Taylor series of order 18 after scaling to norm 1/4, then squaring.

    Compiled and free of LAPACK calls: a BLAS-threaded matrix exponential of a 4x4 matrix
    costs milliseconds on a loaded machine, this one microseconds.  A matrix with a non-finite
    entry (a pole sent to infinity by an optimiser's trial step) has no exponential: the result is
    all NaN, which the fits treat as a step to reject (converting an infinite norm to a whole
    number of squarings overflowed instead).
    """
    n = m.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(m[i, j])
        norm = max(norm, row)
    if not np.isfinite(norm):
        return np.full((n, n), np.nan)
    squarings = 0
    if norm > 0.25:
        # at most 1026 for the largest finite norm (log2 first: norm / 0.25 itself may overflow)
        squarings = int(np.ceil(np.log2(norm) + 2.0))
    a = m * (0.5 ** squarings) if squarings < 1000 else (m * (0.5 ** 500)) * (0.5 ** (squarings - 500))
    e = np.eye(n)
    term = np.eye(n)
    for k in range(1, 19):
        term = (term @ a) / k
        e = e + term
    for _ in range(squarings):
        e = e @ e
    return e


def split_delay(delay_s: float, sample_time_s: float) -> tuple[int, float]:
    """``delay_s`` as ``(m, f)``: whole samples and the fraction ``0 <= f < 1`` of ``sample_time_s``."""
    steps = max(float(delay_s), 0.0) / float(sample_time_s)
    m = int(np.floor(steps + FRACTION_TOL))
    frac = min(max(steps - m, 0.0), 1.0)
    return m, (0.0 if frac < FRACTION_TOL else frac)


@njit(cache=True, nogil=True)
def zoh_parts(a_c, b_c, ts, frac):
    """``(Phi, G0, G1)`` of the module docstring for the continuous ``(A, B)`` (compiled)."""
    n = a_c.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a_c * ((1.0 - frac) * ts)
    m[:n, n] = b_c * ((1.0 - frac) * ts)
    e1 = expm_small(m)
    phi_late = np.ascontiguousarray(e1[:n, :n])
    g0 = np.ascontiguousarray(e1[:n, n])
    g1 = np.zeros(n)
    phi = phi_late
    if frac > 0.0:
        m[:n, :n] = a_c * (frac * ts)
        m[:n, n] = b_c * (frac * ts)
        e2 = expm_small(m)
        phi = phi_late @ np.ascontiguousarray(e2[:n, :n])
        g1 = phi_late @ np.ascontiguousarray(e2[:n, n])
    return phi, g0, g1


@njit(cache=True, nogil=True)
def zoh_kernel(a_c, b_c, c_c, d_c, zpoles, ts, frac):
    """``(b, a)`` of the sampled model without the whole-sample shift: ``b`` of size n + 2, ``a`` of n + 1.

    ``zpoles`` are ``e^(p T)`` of the poles (they give ``a`` exactly); ``b = (a * h)[:n + 2]`` from the
    first ``n + 2`` samples ``h`` of the sampled impulse response.  Compiled: the fits call it in every
    Jacobian.
    """
    n = a_c.shape[0]
    phi, g0, g1 = zoh_parts(a_c, b_c, ts, frac)
    h = np.zeros(n + 2)
    h[1] = np.dot(c_c, g0) + d_c
    row = c_c.copy()                      # C Phi^(k-2)
    for k in range(2, n + 2):
        nxt = row @ phi
        h[k] = np.dot(nxt, g0) + np.dot(row, g1)
        row = nxt
    ac = np.zeros(n + 1, dtype=np.complex128)
    ac[0] = 1.0
    for i in range(zpoles.size):           # prod (1 - z_i q^-1)
        for k in range(i + 1, 0, -1):
            ac[k] -= zpoles[i] * ac[k - 1]
    a = ac.real.copy()
    b = np.zeros(n + 2)
    for k in range(1, n + 2):
        acc = 0.0
        for j in range(min(k, n) + 1):
            acc += a[j] * h[k - j]
        b[k] = acc
    return b, a


def zoh_sensor_tf_ss(a_c, b_c, c_c, d_c, poles, sample_time_s: float, delay_s: float = 0.0,
                     strictly_proper: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH model ``(b, a)`` in powers of z^-1 of a continuous realisation with an input delay.

    Parameters
    ----------
    a_c, b_c, c_c, d_c : ndarray, float
        Continuous realisation ``(A, B, C, D)`` (single input, single output).
    poles : array_like of complex
        The eigenvalues of ``A`` in rad/s (they give ``a`` exactly).
    sample_time_s : float
        Sample time in s.
    delay_s : float
        Input delay in s, ``>= 0``.
    strictly_proper : bool, optional
        ``D == 0``; with no fractional delay the last coefficient of ``b`` is then exactly 0.

    Returns
    -------
    b : ndarray, shape (m + n + 2,)
        ``b[0] = 0``: strictly causal (sensor read before the new input).
    a : ndarray, shape (n + 1,)
        ``a[0] = 1``.
    """
    ts = float(sample_time_s)
    m, frac = split_delay(delay_s, ts)
    a_c = np.ascontiguousarray(np.atleast_2d(np.asarray(a_c, dtype=float)))
    n = a_c.shape[0] if np.asarray(b_c).size else 0
    if n == 0:                              # a static path: the sensor reads the held input, b = [0, d]
        return np.concatenate([np.zeros(m + 1), [float(d_c)]]), np.ones(1)
    b, a = zoh_kernel(a_c, np.ascontiguousarray(b_c, dtype=float), np.ascontiguousarray(c_c, dtype=float),
                      float(d_c), np.exp(np.asarray(poles, dtype=complex) * ts), ts, frac)
    if frac == 0.0 and (strictly_proper if strictly_proper is not None else float(d_c) == 0.0):
        b[-1] = 0.0                         # zero in theory: no rounding residue in exported coefficients
    return np.concatenate([np.zeros(m), b]), a


# --------------------------------------------------------------------------- the cascade realisation


def quadratic_section(wn: float, a1: float, n1: float, n2: float):
    """``wn^2 (n2 s^2 + n1 s + 1) / (s^2 + a1 s + wn^2)`` with states scaled by ``wn``: ``(A, B, C, D)``."""
    a0 = wn * wn
    d = a0 * n2
    c1, c0 = a0 * n1 - d * a1, a0 - d * a0           # remainder c1 s + c0 over the monic denominator
    a = np.array([[-a1, -wn], [wn, 0.0]])
    return a, np.array([wn, 0.0]), np.array([c1 / wn, c0 / wn**2]), d


def first_order_section(w: float, n1: float):
    """``w (n1 s + 1) / (s + w)``: ``(A, B, C, D)``."""
    d = w * n1
    return np.array([[-w]]), np.array([w]), np.array([1.0 - d]), d


def cascade(sections) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The series connection of single-input single-output sections ``(A, B, C, D)``, first one first."""
    a, b, c, d = sections[0]
    for a2, b2, c2, d2 in sections[1:]:
        n1, n2 = a.shape[0], a2.shape[0]
        big = np.zeros((n1 + n2, n1 + n2))
        big[:n1, :n1], big[n1:, n1:], big[n1:, :n1] = a, a2, np.outer(b2, c)
        a, b, c, d = big, np.concatenate([b, b2 * d]), np.concatenate([d2 * c, c2]), d2 * d
    return a, b, c, float(d)


def pair_roots(roots, n_pairs: int):
    """Conjugate pairs, then real roots paired by magnitude (slowest with the next); the fastest odd one alone."""
    roots = np.asarray(roots, dtype=complex)
    tol = 1e-9
    upper = [r for r in roots if r.imag > tol * max(abs(r), 1e-300)]
    reals = sorted((complex(r.real) for r in roots if abs(r.imag) <= tol * max(abs(r), 1e-300)), key=abs)
    pairs = [(r, r.conjugate()) for r in upper]
    lone = reals.pop() if (len(reals) % 2) else None
    while reals:
        pairs.append((reals.pop(0), reals.pop(0)))
    if len(pairs) != n_pairs:
        raise ValueError("the roots do not pair into conjugate factors")
    return pairs, lone


def cascade_realisation(zeros, poles):
    """A realisation ``(A, B, C, D)`` of ``D(s) = prod(1 - s/z_i) / prod(1 - s/p_j)`` (D(0) = 1) as a cascade.

    Pole pairs (conjugate, or two real poles) are second-order sections, an odd real pole a first-order
    one; zero pairs go to the second-order sections first, an odd real zero to the next free section.

    Parameters
    ----------
    zeros, poles : array_like of complex
        Conjugate-closed, no zero at s = 0, ``len(zeros) <= len(poles)``, at least one pole.
    """
    zeros, poles = np.asarray(zeros, dtype=complex), np.asarray(poles, dtype=complex)
    ppairs, plone = pair_roots(poles, poles.size // 2)
    zpairs, zlone = pair_roots(zeros, zeros.size // 2)
    # zero factors as (n1, n2) of 1 + n1 s + n2 s^2
    zq = [(float(-(1.0 / r1 + 1.0 / r2).real), float((1.0 / (r1 * r2)).real)) for r1, r2 in zpairs]
    zl = [float(-1.0 / zlone.real)] if zlone is not None else []
    sections = []
    for r1, r2 in ppairs:
        n1 = n2 = 0.0
        if zq:
            n1, n2 = zq.pop(0)
        elif zl:
            n1 = zl.pop(0)
        sections.append(quadratic_section(float(np.sqrt(abs(r1 * r2))), float(-(r1 + r2).real), n1, n2))
    if plone is not None:
        sections.append(first_order_section(float(-plone.real), zl.pop(0) if zl else 0.0))
    return cascade(sections)


# --------------------------------------------------------------------------- the sampled state space


@dataclass(frozen=True)
class SampledPath:
    """A path ``D(s) e^(-s delay_s)`` sampled for a loop: ``delay_samples`` whole samples, then a state space.

    With ``w_k = u_{k - delay_samples}``: ``x_{k+1} = A x_k + B w_k`` and ``m_k = C x_k + D w_{k-1}``
    (the fractional part of the delay is one state of ``x``, holding ``w_{k-1}``).

    Attributes
    ----------
    a : ndarray, shape (n, n)
    b, c : ndarray, shape (n,)
    d : float
    delay_samples : int
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    delay_samples: int

    def with_delay_states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """One state space ``(A, B, C, D)`` with the whole-sample delay as a shift register of states too.

        Same convention (``m_k = C x_k + D u_{k-1}``, ``x_{k+1} = A x_k + B u_k``).
        """
        m = int(self.delay_samples)
        if m == 0:
            return self.a, self.b, self.c, float(self.d)
        n = self.b.size
        # states [r_1 .. r_L, x] with r_i = u_{k-i}: x_{k+1} = A x_k + B r_m, and D w_{k-1} = D u_{k-1-m} = D r_{m+1}
        length = m + (1 if self.d != 0.0 else 0)
        big = np.zeros((length + n, length + n))
        for i in range(1, length):
            big[i, i - 1] = 1.0
        big[length:, length:] = self.a
        big[length:, m - 1] = self.b
        bb = np.zeros(length + n)
        bb[0] = 1.0
        cc = np.zeros(length + n)
        cc[length:] = self.c
        if self.d != 0.0:
            cc[m] = self.d
        return big, bb, cc, 0.0


def sampled_path(a_c, b_c, c_c, d_c, sample_time_s: float, delay_s: float = 0.0) -> SampledPath:
    """:class:`SampledPath` of a continuous realisation with an input delay (module docstring).

    Without a fractional delay ``(A, B, C, D) = (Phi, G0, C, D)``; with one, the state is
    ``[x; w_{k-1}]``: ``A = [[Phi, G1], [0, 0]]``, ``B = [G0; 1]``, ``C = [C, D]``, ``D = 0``.
    """
    ts = float(sample_time_s)
    m, frac = split_delay(delay_s, ts)
    a_c = np.ascontiguousarray(np.atleast_2d(np.asarray(a_c, dtype=float)))
    n = int(np.asarray(b_c).size)
    if n == 0:
        return SampledPath(np.zeros((0, 0)), np.zeros(0), np.zeros(0), float(d_c), m)
    phi, g0, g1 = zoh_parts(a_c, np.ascontiguousarray(b_c, dtype=float), ts, frac)
    c_c = np.asarray(c_c, dtype=float).ravel()
    if frac == 0.0:
        return SampledPath(phi, g0, c_c.copy(), float(d_c), m)
    a = np.zeros((n + 1, n + 1))
    a[:n, :n], a[:n, n] = phi, g1
    return SampledPath(a, np.concatenate([g0, [1.0]]), np.concatenate([c_c, [float(d_c)]]), 0.0, m)


def canonical_realisation(num_x, den_x, omega: float):
    """Controllable canonical realisation ``(A, B, C, D)`` in s of ``n(x) / d(x)``, ``x = s / omega``.

    The polynomials (descending powers of x, ``len(num_x) <= len(den_x)``) are in the scaled variable, which
    keeps the matrix exponential conditioned; ``A = omega A_x``, ``B = omega B_x``.
    """
    den = np.asarray(den_x, dtype=float) / den_x[0]
    num = np.asarray(num_x, dtype=float) / den_x[0]
    n = den.size - 1
    num = np.concatenate([np.zeros(n + 1 - num.size), num])
    d_ff = float(num[0])
    c = num[1:] - d_ff * den[1:]
    a = np.zeros((n, n))
    a[0, :] = -den[1:]
    a[1:, :-1] += np.eye(n - 1)
    b = np.zeros(n)
    if n:
        b[0] = 1.0
    return omega * a, omega * b, c, d_ff
