"""The shared parts of the frequency-response and broadband fits of ``G(s) = K D(s) exp(-s delay_s)``.

Parametrisation of D(s) (D(0) = 1 exactly, stable poles, conjugate pairs by construction)::

    D(s) = prod_i z_i(s) / prod_j p_j(s),   every factor 1 at s = 0

    pole pair    p(s) = 1 + 2 zeta s / wn + (s / wn)^2,   wn = omega_ref e^a, zeta = e^b   (a, b free)
    real pole    p(s) = 1 + s / w,                         w = omega_ref e^c
    zero pair    z(s) = 1 + b1 (s / wq) + b2 (s / wq)^2    (b1, b2 free: non-minimum-phase zeros allowed)
    real zero    z(s) = 1 + b (s / wq)

``wq`` is a fixed scale per zero factor (the magnitude of its zeros at the start), so every
parameter is of order one.  A pole pair with ``zeta >= 1`` is two real poles, so the optimiser moves
freely between real and complex poles; the log-parameters keep the poles stable and make the
frequency and damping of a mode two parameters of their own (their standard deviations are direct).

Sampling: :func:`zoh_sensor_tf` samples ``K D(s) e^(-s delay)`` exactly with a zero-order hold,
for any delay (a whole number of samples plus a fraction), with the sensor read before the new input
(``b[0] = 0``: the convention of :meth:`piezo_ident.models.dynamics.Dynamics.sensor_tf`), from a
cascade realisation of the factors (each section scaled by its own frequency, so a slow real pole
beside a kHz mode stays well conditioned), through the project's one ZOH implementation
(:mod:`piezo_ident.models.sampling`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import FitError
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.sampling import (cascade, expm_small, first_order_section, pair_roots, quadratic_section,
                                         zoh_sensor_tf_ss)
from piezo_ident.identify.dynamics.numdiff import finite_differences

#: a root whose standard deviation exceeds this fraction of its magnitude is reported as poorly determined
POORLY_DETERMINED_REL_STD = 0.5


# --------------------------------------------------------------------------- the parametrisation


class RationalForm:
    """Map between a parameter vector and D(s) with ``n_zeros`` zeros and ``n_poles`` poles.

    Parameters
    ----------
    n_zeros, n_poles : int
        ``0 <= n_zeros <= n_poles``, ``n_poles >= 1``.
    omega_ref : float
        Reference frequency in rad/s of the pole parameters.
    zero_scales : array_like, optional
        ``wq`` of each zero factor in rad/s (pairs first, then the real zero); ``omega_ref`` when omitted.

    Notes
    -----
    The vector is ``[a_1, b_1, ..., (c), b1_1, b2_1, ..., (b)]``: the pole pairs, the real pole when
    ``n_poles`` is odd, the zero pairs, the real zero when ``n_zeros`` is odd.
    """

    def __init__(self, n_zeros: int, n_poles: int, omega_ref: float, zero_scales=None):
        self.nz, self.np_ = int(n_zeros), int(n_poles)
        self.n_pq, self.n_pl = self.np_ // 2, self.np_ % 2
        self.n_zq, self.n_zl = self.nz // 2, self.nz % 2
        self.omega_ref = float(omega_ref)
        n_zf = self.n_zq + self.n_zl
        self.zero_scales = (np.full(n_zf, self.omega_ref) if zero_scales is None
                            else np.asarray(zero_scales, dtype=float).reshape(n_zf))

    @property
    def size(self) -> int:
        return self.nz + self.np_

    def bounds(self, omega_lo: float, omega_hi: float) -> tuple[np.ndarray, np.ndarray]:
        """Parameter bounds keeping every pole's magnitude in ``[omega_lo, omega_hi]`` rad/s (zeros free)."""
        lo, hi = np.full(self.size, -np.inf), np.full(self.size, np.inf)
        wl, wh = np.log(omega_lo / self.omega_ref), np.log(omega_hi / self.omega_ref)
        for q in range(self.n_pq):
            lo[2 * q], hi[2 * q] = wl, wh
            lo[2 * q + 1], hi[2 * q + 1] = np.log(1e-4), np.log(1e2)
        if self.n_pl:
            lo[self.np_ - 1], hi[self.np_ - 1] = wl, wh
        return lo, hi

    def log_response(self, theta: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``log D(s)`` and its derivatives with respect to ``theta``, shape (M,) and (M, size)."""
        s = np.asarray(s, dtype=complex)
        out = np.zeros(s.size, dtype=complex)
        jac = np.zeros((s.size, self.size), dtype=complex)
        i = 0
        for _ in range(self.n_pq):
            wn, zeta = self.omega_ref * np.exp(theta[i]), np.exp(theta[i + 1])
            u = s / wn
            f = 1.0 + 2.0 * zeta * u + u * u
            out -= np.log(f)
            jac[:, i] = (2.0 * zeta * u + 2.0 * u * u) / f
            jac[:, i + 1] = -2.0 * zeta * u / f
            i += 2
        if self.n_pl:
            u = s / (self.omega_ref * np.exp(theta[i]))
            f = 1.0 + u
            out -= np.log(f)
            jac[:, i] = u / f
            i += 1
        for q in range(self.n_zq):
            y = s / self.zero_scales[q]
            f = 1.0 + theta[i] * y + theta[i + 1] * y * y
            out += np.log(f)
            jac[:, i] = y / f
            jac[:, i + 1] = y * y / f
            i += 2
        if self.n_zl:
            y = s / self.zero_scales[-1]
            f = 1.0 + theta[i] * y
            out += np.log(f)
            jac[:, i] = y / f
        return out, jac

    def roots(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(zeros, poles)`` in rad/s, factor by factor (a pair as ``[+im, -im]`` or ``[larger, smaller]``)."""
        poles, zeros = [], []
        i = 0
        for _ in range(self.n_pq):
            wn, zeta = self.omega_ref * np.exp(theta[i]), np.exp(theta[i + 1])
            if zeta < 1.0:
                p = complex(-zeta * wn, wn * np.sqrt(1.0 - zeta * zeta))
                poles += [p, p.conjugate()]
            else:
                big = -wn * (zeta + np.sqrt(zeta * zeta - 1.0))
                poles += [complex(big), complex(wn * wn / big)]
            i += 2
        if self.n_pl:
            poles.append(complex(-self.omega_ref * np.exp(theta[i])))
            i += 1
        for q in range(self.n_zq):
            zeros += [self.zero_scales[q] * y for y in _quadratic_roots(theta[i], theta[i + 1])]
            i += 2
        if self.n_zl:
            b = theta[i] if theta[i] != 0.0 else 1e-300
            zeros.append(complex(-self.zero_scales[-1] / b))
        return np.array(zeros, dtype=complex), np.array(poles, dtype=complex)

    def dynamics(self, theta: np.ndarray, extra: dict | None = None) -> Dynamics:
        zeros, poles = self.roots(theta)
        return Dynamics(zeros=zeros, poles=poles, extra=dict(extra or {}))

    @classmethod
    def from_roots(cls, zeros, poles, omega_ref: float) -> tuple["RationalForm", np.ndarray]:
        """A form and its parameters for given roots (conjugate-closed, stable poles, no zero at 0)."""
        zeros, poles = np.asarray(zeros, dtype=complex), np.asarray(poles, dtype=complex)
        form = cls(zeros.size, poles.size, omega_ref)
        theta = []
        pairs, lone = _pair_up(poles, form.n_pq)
        for r1, r2 in pairs:
            wn = np.sqrt(abs(r1 * r2))
            zeta = max(-(r1 + r2).real / (2.0 * wn), 1e-6)
            theta += [np.log(wn / omega_ref), np.log(zeta)]
        if lone is not None:
            theta.append(np.log(max(abs(lone.real), 1e-12 * omega_ref) / omega_ref))
        scales = []
        pairs, lone = _pair_up(zeros, form.n_zq)
        for r1, r2 in pairs:
            wq = np.sqrt(abs(r1 * r2))
            scales.append(wq)
            theta += [float(-(1.0 / r1 + 1.0 / r2).real * wq), float((wq * wq / (r1 * r2)).real)]
        if lone is not None:
            wq = abs(lone.real)
            scales.append(wq)
            theta.append(float(-wq / lone.real))
        form.zero_scales = np.array(scales, dtype=float)
        return form, np.array(theta, dtype=float)

    def state_space(self, theta: np.ndarray):
        """A cascade realisation ``(A, B, C, D)`` of D(s), each section in its own frequency scale."""
        sections = []
        zq = [(theta[self.np_ + 2 * q], theta[self.np_ + 2 * q + 1], self.zero_scales[q]) for q in range(self.n_zq)]
        zl = ([(theta[self.size - 1], self.zero_scales[-1])] if self.n_zl else [])
        i = 0
        for _ in range(self.n_pq):
            wn, zeta = self.omega_ref * np.exp(theta[i]), np.exp(theta[i + 1])
            n2, n1 = 0.0, 0.0
            if zq:
                b1, b2, wq = zq.pop(0)
                n1, n2 = b1 / wq, b2 / wq**2
            elif zl:
                b, wq = zl.pop(0)
                n1 = b / wq
            sections.append(quadratic_section(wn, 2.0 * zeta * wn, n1, n2))
            i += 2
        if self.n_pl:
            w = self.omega_ref * np.exp(theta[i])
            n1 = 0.0
            if zl:
                b, wq = zl.pop(0)
                n1 = b / wq
            sections.append(first_order_section(w, n1))
        return cascade(sections)


def _quadratic_roots(b1: float, b2: float) -> list[complex]:
    """Roots ``y`` of ``b2 y^2 + b1 y + 1 = 0`` (numerically stable; a vanishing b2 sends one to infinity)."""
    b2 = b2 if b2 != 0.0 else 1e-300
    disc = b1 * b1 - 4.0 * b2
    if disc < 0:
        re, im = -b1 / (2.0 * b2), np.sqrt(-disc) / (2.0 * abs(b2))
        return [complex(re, im), complex(re, -im)]
    q = -(b1 + np.copysign(np.sqrt(disc), b1)) / 2.0
    if q == 0.0:
        q = 1e-300
    return [complex(q / b2), complex(1.0 / q)]


def _pair_up(roots: np.ndarray, n_pairs: int) -> tuple[list, complex | None]:
    """Conjugate pairs, then real roots paired by magnitude; the odd real root (the fastest) alone."""
    try:
        return pair_roots(roots, n_pairs)
    except ValueError:
        raise FitError("the zeros and poles do not pair into conjugate factors") from None


# --------------------------------------------------------------------------- evaluation and sampling


def continuous_response(form: RationalForm, theta: np.ndarray, static_gain: float, delay_s: float,
                        omega_rad_s: np.ndarray) -> np.ndarray:
    """``K D(j w) exp(-j w delay)`` on the frequencies ``omega_rad_s``."""
    s = 1j * np.asarray(omega_rad_s, dtype=float)
    logd, _ = form.log_response(theta, s)
    return static_gain * np.exp(logd - s * delay_s)


def _augmented_exp(a: np.ndarray, b: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``(exp(A t), int_0^t exp(A r) dr B)`` from one matrix exponential.

    The step fit's compiled exponential: ``scipy.linalg.expm`` calls threaded BLAS and took
    milliseconds per 7x7 matrix on a loaded machine, the compiled one microseconds.
    """
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n], m[:n, n] = a * t, b * t
    e = expm_small(m)
    return e[:n, :n], e[:n, n]


def zoh_sensor_tf(form: RationalForm, theta: np.ndarray, delay_s: float, sample_time_s: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH model ``(b, a)`` in powers of z^-1 of ``D(s) exp(-s delay_s)``, sensor read before the new input.

    With ``delay_s = (m + f) T``, ``0 <= f < 1``, the held input reaches the plant as ``u_{k-m-1}`` for
    the first ``f T`` of the interval and as ``u_{k-m}`` for the rest, so ``x_{k+1} = Phi x_k + G0 u_{k-m}
    + G1 u_{k-m-1}`` and the sensor reads ``C x_k + D u_{k-m-1}``; ``b`` is that, ``b[0] = 0``, ``a[0] = 1``.

    Returns
    -------
    b : ndarray, shape (m + n + 2,)
    a : ndarray, shape (n + 1,)
    """
    a_c, b_c, c_c, d_c = form.state_space(theta)
    _, poles = form.roots(theta)
    return zoh_sensor_tf_ss(a_c, b_c, c_c, d_c, poles, sample_time_s, delay_s, strictly_proper=form.nz < form.np_)


def sample_dynamics(dynamics: Dynamics, sample_time_s: float, delay_s: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH model ``(b, a)`` of ``D(s) exp(-s delay_s)`` with the sensor convention (``b[0] = 0``).

    For ``delay_s = 0`` the same model as :meth:`Dynamics.sensor_tf`; a delay of a whole number of
    samples prepends that many zeros to ``b``, a fraction of a sample is sampled exactly.

    Parameters
    ----------
    dynamics : Dynamics
    sample_time_s : float
        Sample time in s.
    delay_s : float
        Input delay in s, ``>= 0``.

    Returns
    -------
    b, a : ndarray
        Coefficients in powers of z^-1, ``a[0] = 1``, ``b[0] = 0``.
    """
    from dataclasses import replace

    return replace(dynamics, delay_s=float(delay_s), extra={}).sensor_tf(sample_time_s)


# --------------------------------------------------------------------------- the optimiser


@dataclass
class LMResult:
    """Outcome of :func:`levenberg_marquardt`: the parameters, ``sum(r^2)``, and whether it converged.

    ``iterations`` counts the evaluations of the residual; ``residual`` and ``jacobian`` are those at ``x``.
    """

    x: np.ndarray
    cost: float
    converged: bool
    message: str
    iterations: int
    residual: np.ndarray
    jacobian: np.ndarray


def levenberg_marquardt(fun, jac, x0, *, lower=None, upper=None, max_iter: int = 100, ftol: float = 1e-10,
                        gtol: float = 1e-9) -> LMResult:
    """Levenberg-Marquardt on the normal equations with Marquardt's diagonal scaling and box bounds.

    Kept although ``scipy.optimize.least_squares`` is as fast on whole commands (``bench_numerics.py``): on
    two fits the tests hold, scipy's bounded methods (trust-region reflective and dogbox) wandered to a pole
    far beyond the band or into a pole-zero cancellation, where this one stays with the start's basin: the
    sampled frequency-response start of the joint (MISO) fit (``test_axes``) and a 20 %-noise response with
    forced orders (``test_frf_stages``, trust-region reflective).  The step fit uses MINPACK's.

    The normal equations (one BLAS product ``J^T J``) are several times cheaper than the QR of
    MINPACK on the 1e5-row problems of the broadband fit; the diagonal scaling keeps them
    conditioned for parameters of order one.  A parameter at a bound whose gradient pushes
    outward is held there.  Converged: the predicted relative decrease of the cost falls below
    ``ftol`` or the scaled gradient below ``gtol``; otherwise ``converged`` is False and
    ``message`` says why (the caller warns in its own words).
    """
    x = np.asarray(x0, dtype=float).copy()
    lo = np.full(x.size, -np.inf) if lower is None else np.asarray(lower, float)
    hi = np.full(x.size, np.inf) if upper is None else np.asarray(upper, float)
    x = np.minimum(np.maximum(x, lo), hi)          # np.clip's values, without its overhead in the loop below
    with np.errstate(all="ignore"):
        r = fun(x)
    cost = float(r @ r) if np.all(np.isfinite(r)) else np.inf
    if not np.isfinite(cost):
        raise FitError("the model cannot be evaluated at the starting point")
    with np.errstate(all="ignore"):
        j = jac(x, r)
    lam = 1e-3
    for it in range(1, max_iter + 1):
        g = j.T @ r
        a = j.T @ j
        diag = np.diag(a)
        d = np.maximum(diag, 1e-12 * max(float(np.max(diag)), 1e-300))
        free = ~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))
        every = bool(free.all())
        g_free, d_free = (g, d) if every else (g[free], d[free])
        if np.max(np.abs(g_free) / np.sqrt(d_free * max(cost, 1e-300)), initial=0.0) < gtol:
            return LMResult(x, cost, True, "gradient vanishes", it, r, j)
        # what the damping loop does not change, once per iteration
        a_free = a if every else a[np.ix_(free, free)]
        d_diag, minus_g = np.diag(d_free), -g_free
        while True:
            af = a_free + lam * d_diag
            try:
                solved = np.linalg.solve(af, minus_g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                if lam > 1e16:
                    return LMResult(x, cost, False, "the normal equations are singular", it, r, j)
                continue
            if every:
                step = solved
            else:
                step = np.zeros(x.size)
                step[free] = solved
            x_new = np.minimum(np.maximum(x + step, lo), hi)
            with np.errstate(all="ignore"):
                r_new = fun(x_new)
            c_new = float(r_new @ r_new) if np.isfinite(r_new).all() else np.inf
            if c_new < cost:
                break
            lam *= 10.0
            if lam > 1e16:
                # no step lowers the cost: a minimum to working precision when the gradient is small
                small = np.max(np.abs(g_free) / np.sqrt(d_free * max(cost, 1e-300)), initial=0.0) < 1e-5
                return LMResult(x, cost, bool(small), "no step lowers the cost", it, r, j)
        decrease = (cost - c_new) / cost
        x, r, cost = x_new, r_new, c_new
        lam = max(lam / 10.0, 1e-12)
        with np.errstate(all="ignore"):
            j = jac(x, r)
        if not np.all(np.isfinite(j)):
            return LMResult(x, cost, False, "the Jacobian is not finite", it, r, j)
        if decrease < ftol:
            return LMResult(x, cost, True, "the cost no longer decreases", it, r, j)
    return LMResult(x, cost, False, f"no convergence in {max_iter} iterations", max_iter, r, j)


def least_squares_qr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``argmin |a x - b|`` of a tall, real ``a``, its columns scaled to unit norm first: ``numpy.linalg.lstsq``.

    A column with no independent part gets the minimum-norm coefficient (zero for a zero column).
    """
    a = np.asarray(a, dtype=float)
    scale = np.linalg.norm(a, axis=0)
    scale[scale == 0] = 1.0
    return np.linalg.lstsq(a / scale, np.asarray(b, dtype=float), rcond=None)[0] / scale


def covariance(jac: np.ndarray, cost: float, n_residuals: int) -> tuple[np.ndarray, float]:
    """``s^2 (J^T J)^-1`` with ``s^2 = cost / (rows - parameters)``, columns scaled to unit norm first."""
    p = jac.shape[1]
    s2 = float(cost) / max(n_residuals - p, 1)
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0] = 1.0
    js = jac / scale
    cov = s2 * np.linalg.pinv(js.T @ js, rcond=1e-13, hermitian=True) / np.outer(scale, scale)
    return cov, s2


# --------------------------------------------------------------------------- uncertainty of the roots


def _root_jacobian(form: RationalForm, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d zeros / d theta and d poles / d theta (complex, central differences), shapes (nz, size), (np, size)."""
    jz = np.zeros((form.nz, form.size), dtype=complex)
    jp = np.zeros((form.np_, form.size), dtype=complex)
    for i in range(form.size):
        h = 1e-6 * max(1.0, abs(theta[i]))
        tp, tm = theta.copy(), theta.copy()
        tp[i] += h
        tm[i] -= h
        zp, pp = form.roots(tp)
        zm, pm = form.roots(tm)
        jz[:, i], jp[:, i] = (zp - zm) / (2 * h), (pp - pm) / (2 * h)
    return jz, jp


def root_uncertainty(form: RationalForm, theta: np.ndarray, cov: np.ndarray) -> tuple[dict, list]:
    """The ``uncertainty`` section (step-fit shape) and the modes, from the covariance of ``theta``.

    Parameters
    ----------
    form : RationalForm
    theta : ndarray, shape (size,)
        Parameters of D(s).
    cov : ndarray, shape (size, size)
        Their covariance.

    Returns
    -------
    uncertainty : dict
        ``gain_std``, ``zeros_std`` and ``poles_std`` (``[re, im]`` standard deviations in rad/s),
        ``poorly_determined`` (roots whose std exceeds 50 % of their magnitude) and ``covariance``
        (``parameters``: ``[kind, index, part]``, one entry per real root and two per pair, the member
        with a positive imaginary part; ``matrix``: their joint covariance in (rad/s)^2).
    modes : list of dict
        Per complex pole pair: ``frequency_hz``, ``damping`` and their standard deviations.
    """
    zeros, poles = form.roots(theta)
    jz, jp = _root_jacobian(form, theta)
    rows, labels, stds = [], [], {"zero": [], "pole": []}
    poor = []
    for kind, roots, jr in (("zero", zeros, jz), ("pole", poles, jp)):
        for i, (r, g) in enumerate(zip(roots, jr)):
            var_re, var_im = float(g.real @ cov @ g.real), float(g.imag @ cov @ g.imag)
            sd = [float(np.sqrt(max(var_re, 0.0))), float(np.sqrt(max(var_im, 0.0)))]
            stds[kind].append(sd)
            if r.imag >= 0 and not np.hypot(*sd) <= POORLY_DETERMINED_REL_STD * abs(r):
                poor.append(f"{kind} {format_root(r)} rad/s (std {np.hypot(*sd):.3g}, "
                            f"{100 * np.hypot(*sd) / max(abs(r), 1e-300):.0f} %)")
            if r.imag < 0:
                continue
            rows.append(g.real)
            labels.append([kind, i, "re"])
            if r.imag > 0:
                rows.append(g.imag)
                labels.append([kind, i, "im"])
    matrix = []
    if rows:
        jr = np.array(rows)
        c = jr @ cov @ jr.T
        matrix = [[float(x) for x in row] for row in 0.5 * (c + c.T)]

    def gain(t):
        return form.dynamics(t).gain

    gg = finite_differences(gain, theta, range(form.size), central=True)
    modes = []
    for i, (p, g) in enumerate(zip(poles, jp)):
        if p.imag <= 0:
            continue
        wn = abs(p)
        grad_w = np.array([p.real, p.imag]) / wn
        grad_z = np.array([-p.imag**2, p.real * p.imag]) / wn**3
        c2 = np.array([g.real, g.imag]) @ cov @ np.array([g.real, g.imag]).T
        modes.append({"pole_index": i, "frequency_hz": float(wn / (2 * np.pi)), "damping": float(-p.real / wn),
                      "frequency_std_hz": float(np.sqrt(max(grad_w @ c2 @ grad_w, 0.0)) / (2 * np.pi)),
                      "damping_std": float(np.sqrt(max(grad_z @ c2 @ grad_z, 0.0)))})
    unc = {"gain_std": float(np.sqrt(max(gg @ cov @ gg, 0.0))), "zeros_std": stds["zero"], "poles_std": stds["pole"],
           "poorly_determined": poor, "covariance": {"parameters": labels, "matrix": matrix}}
    return unc, modes


def format_root(r: complex) -> str:
    r = complex(r)
    if abs(r.imag) <= 1e-9 * max(abs(r), 1e-300):
        return f"{r.real:+.5g}"
    return f"{r.real:+.5g}{r.imag:+.5g}j"
