"""How much model error the IMC loop tolerates, and how much the fit's uncertainty claims (paper eq. 9).

The IMC loop with plant ``G = Ĝ (1 + Δ)`` has the characteristic equation ``1 + T Δ = 0``, so it
stays stable for every multiplicative error with ``|Δ(e^{jωT})| < 1 / |T(e^{jωT})|`` (small-gain
theorem).  :func:`robustness_figure` evaluates ``1 / |T|`` up to the Nyquist frequency and compares
it with the 1-σ error the fit states (:func:`model_uncertainty`: the roots' joint covariance written
by fit-dynamics, else each root's standard deviation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.control.imc.factor import internal_model_tf
from piezo_ident.errors import ModelError
from piezo_ident.models.dynamics import Dynamics


@dataclass(frozen=True)
class Robustness:
    """The robustness figure of an IMC design.

    The IMC loop with plant ``G = Ĝ (1 + Δ)`` has the characteristic
    equation ``1 + T Δ = 0`` (eq. 9), so it stays stable for every
    multiplicative error with ``|Δ(e^{jωT})| < 1 / |T(e^{jωT})|``.

    Attributes
    ----------
    omega_rad_s : ndarray, shape (M,)
        Log-spaced angular frequencies up to the Nyquist frequency.
    tolerated : ndarray, shape (M,)
        ``1 / |T|``: the largest multiplicative model error tolerated at each frequency.
    min_tolerated, min_tolerated_at_rad_s : float
        Its minimum over the grid and where.
    uncertainty : ndarray or None, shape (M,)
        ``|ΔD / D|`` of the fitted dynamics from its ±1 standard deviations, when the model states them.
    margin, margin_at_rad_s : float or None
        ``min(tolerated / uncertainty)`` and where (> 1: the 1-σ model error is tolerated).
    """

    omega_rad_s: np.ndarray = field(repr=False)
    tolerated: np.ndarray = field(repr=False)
    min_tolerated: float
    min_tolerated_at_rad_s: float
    uncertainty: np.ndarray | None = field(default=None, repr=False)
    margin: float | None = None
    margin_at_rad_s: float | None = None

    def tolerates(self, error_magnitude) -> bool:
        """True when a multiplicative error ``|Δ|`` on :attr:`omega_rad_s` stays below ``1/|T|`` everywhere."""
        err = np.asarray(error_magnitude, dtype=float)
        return bool(np.all(err < self.tolerated))

    def to_dict(self) -> dict:
        d = {"min_tolerated_error": self.min_tolerated, "min_tolerated_at_rad_s": self.min_tolerated_at_rad_s,
             "uncertainty_margin": self.margin, "uncertainty_margin_at_rad_s": self.margin_at_rad_s,
             "omega_rad_s": self.omega_rad_s, "tolerated_error": self.tolerated}
        if self.uncertainty is not None:
            d["model_uncertainty"] = self.uncertainty
        return d



def _uncertainty_std(dynamics: Dynamics) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Standard deviations of the poles and zeros, from whatever the dynamics section states.

    Accepted (the first found wins): ``uncertainty: {poles_std, zeros_std}`` or
    ``{poles, zeros}``, ``std: {poles, zeros}``, top-level ``poles_std`` / ``zeros_std``.
    Each entry is ``[std_re, std_im]`` or a scalar (on the real part).
    """
    ex = dynamics.extra or {}
    cands = []
    for key in ("uncertainty", "std", "standard_deviation"):
        sec = ex.get(key)
        if isinstance(sec, dict):
            cands.append((sec.get("poles_std", sec.get("poles")), sec.get("zeros_std", sec.get("zeros"))))
    cands.append((ex.get("poles_std"), ex.get("zeros_std")))

    def parse(x, n):
        if x is None:
            return None
        try:
            arr = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            return None
        if arr.ndim == 2 and arr.shape[1] == 2:
            arr = arr[:, 0] + 1j * arr[:, 1]
        arr = arr.ravel().astype(complex)
        if arr.size != n or not np.all(np.isfinite(arr)):
            return None
        return arr

    for p, z in cands:
        ps, zs = parse(p, dynamics.poles.size), parse(z, dynamics.zeros.size)
        if ps is not None or zs is not None:
            return ps, zs
    return None, None


def _roots_covariance(dynamics: Dynamics) -> tuple[list, np.ndarray] | None:
    """The joint covariance ``uncertainty.covariance`` of the roots (fit-dynamics writes it), None when absent or unusable."""
    sec = (dynamics.extra or {}).get("uncertainty")
    cov = sec.get("covariance") if isinstance(sec, dict) else None
    if not isinstance(cov, dict):
        return None
    labels = cov.get("parameters")
    try:
        matrix = np.asarray(cov.get("matrix"), dtype=float)
    except (TypeError, ValueError):
        return None
    if not isinstance(labels, list) or not labels or matrix.shape != (len(labels), len(labels)) \
            or not np.all(np.isfinite(matrix)):
        return None
    sizes = {"zero": dynamics.zeros.size, "pole": dynamics.poles.size}
    for lab in labels:
        if not (isinstance(lab, list) and len(lab) == 3 and lab[0] in sizes and isinstance(lab[1], int)
                and 0 <= lab[1] < sizes[lab[0]] and lab[2] in ("re", "im")):
            return None
    return labels, matrix


def _relative_error(nominal: Dynamics, actual: Dynamics, omega_rad_s, sample_time_s: float) -> np.ndarray:
    """``G/Ĝ - 1`` (complex) on a frequency grid, both sampled with the sensor convention."""
    g0 = internal_model_tf(nominal, sample_time_s).freqresp(omega_rad_s, sample_time_s)
    g1 = internal_model_tf(actual, sample_time_s).freqresp(omega_rad_s, sample_time_s)
    return g1 / g0 - 1.0


def _covariance_uncertainty(dynamics: Dynamics, labels: list, matrix: np.ndarray, omega: np.ndarray,
                            sample_time_s: float) -> np.ndarray | None:
    """1-σ of ``|G/Ĝ - 1|`` from the roots' joint covariance (first order: ``sqrt(dᴴ C d)``)."""
    derivs = []
    for kind, index, part in labels:
        r = (dynamics.zeros if kind == "zero" else dynamics.poles)[index]
        h = 1e-6 * max(abs(r), 1.0)
        step = h if part == "re" else 1j * h
        plus = _perturbed(dynamics, kind[0], index, step)
        minus = _perturbed(dynamics, kind[0], index, -step)
        if plus is None or minus is None:
            return None
        derivs.append((_relative_error(dynamics, plus, omega, sample_time_s)
                       - _relative_error(dynamics, minus, omega, sample_time_s)) / (2.0 * h))
    d = np.array(derivs)                                   # (parameters, frequencies)
    var = np.einsum("pw,pq,qw->w", d.real, matrix, d.real) + np.einsum("pw,pq,qw->w", d.imag, matrix, d.imag)
    return np.sqrt(np.maximum(var, 0.0))


def model_error(nominal: Dynamics, actual: Dynamics, omega_rad_s, sample_time_s: float) -> np.ndarray:
    """``|G/Ĝ - 1|`` on a frequency grid for two D(s) sampled with the sensor convention.

    Parameters
    ----------
    nominal, actual : Dynamics
    omega_rad_s : array_like, shape (M,)
    sample_time_s : float

    Returns
    -------
    ndarray, shape (M,)
        The multiplicative model error to compare with :attr:`Robustness.tolerated`.
    """
    return np.abs(_relative_error(nominal, actual, omega_rad_s, sample_time_s))


def _perturbed(dynamics: Dynamics, which: str, index: int, delta: complex) -> Dynamics | None:
    z, p = dynamics.zeros.copy(), dynamics.poles.copy()
    arr = z if which == "z" else p
    x = arr[index]
    arr[index] = x + delta
    if abs(x.imag) > 0:  # keep the conjugate partner consistent
        partner = int(np.argmin(np.abs(arr - np.conj(x)) + (np.arange(arr.size) == index) * 1e300))
        arr[partner] = np.conj(arr[index])
    try:
        return Dynamics(zeros=z, poles=p, delay_s=dynamics.delay_s)
    except ModelError:
        return None


def model_uncertainty(dynamics: Dynamics, omega: np.ndarray, sample_time_s: float) -> np.ndarray | None:
    """1-σ multiplicative model error ``|ΔG / G|`` the fit states, on a frequency grid.

    From the roots' joint covariance (``uncertainty.covariance``) when the model has it, else
    from each root's standard deviation on its own (root-sum-square).

    Parameters
    ----------
    dynamics : Dynamics
        D(s) with its ``extra`` keys as read from the model.
    omega : ndarray, shape (M,)
        Angular frequencies in rad/s.
    sample_time_s : float
        Sample time in s (both models sampled with the sensor convention).

    Returns
    -------
    ndarray, shape (M,), or None
        None when the model states no usable uncertainty.
    """
    joint = _roots_covariance(dynamics)
    if joint is not None:
        unc = _covariance_uncertainty(dynamics, *joint, omega, sample_time_s)
        if unc is not None:
            return unc
    ps, zs = _uncertainty_std(dynamics)
    if ps is None and zs is None:
        return None
    parts = []
    seen: set = set()
    for which, stds, roots in (("p", ps, dynamics.poles), ("z", zs, dynamics.zeros)):
        if stds is None:
            continue
        for i, (s, r) in enumerate(zip(stds, roots)):
            key = (which, round(r.real, 9), round(abs(r.imag), 9))
            if key in seen or (s == 0):
                continue
            seen.add(key)
            worst = np.zeros(omega.size)
            for sign in (1.0, -1.0):
                d = _perturbed(dynamics, which, i, sign * complex(s.real, s.imag if r.imag else 0.0))
                if d is not None:
                    worst = np.maximum(worst, model_error(dynamics, d, omega, sample_time_s))
            parts.append(worst)
    if not parts:
        return None
    return np.sqrt(np.sum(np.square(parts), axis=0))  # root-sum-square of independent 1-σ errors


def robustness_figure(q: DiscreteTF, g: DiscreteTF, dynamics: Dynamics, sample_time_s: float) -> Robustness:
    """``1 / |T|``, ``T = Q Ĝ``, on 300 log-spaced frequencies up to Nyquist, and its margin over the fit's 1-σ error.

    Parameters
    ----------
    q, g : DiscreteTF
        ``Q(z)`` and ``Ĝ(z)``.
    dynamics : Dynamics
        The D(s) Ĝ was sampled from (for the uncertainty it states).
    sample_time_s : float
        Sample time in s.

    Returns
    -------
    Robustness
    """
    nyq = math.pi / sample_time_s
    omega = np.geomspace(nyq * 1e-5, nyq, 300)
    t = np.abs(q.freqresp(omega, sample_time_s) * g.freqresp(omega, sample_time_s))
    tol = 1.0 / np.maximum(t, 1e-300)
    k = int(np.argmin(tol))
    unc = model_uncertainty(dynamics, omega, sample_time_s)
    margin = at = None
    if unc is not None and np.any(unc > 0):
        ratio = np.where(unc > 0, tol / np.where(unc > 0, unc, 1.0), np.inf)
        j = int(np.argmin(ratio))
        margin, at = float(ratio[j]), float(omega[j])
    return Robustness(omega_rad_s=omega, tolerated=tol, min_tolerated=float(tol[k]),
                      min_tolerated_at_rad_s=float(omega[k]), uncertainty=unc, margin=margin, margin_at_rad_s=at)

