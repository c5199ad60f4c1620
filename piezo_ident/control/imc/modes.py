"""The lightly damped modes of D(s), their fitted uncertainty, and the plants a robust design is checked on.

A *mode* is a complex pole pair ``p, p̄`` of D(s): natural frequency ``ω = |p|``, damping
``ζ = -Re p / |p|``.  Cancelling it (``Q = F / Ĝ₋`` with the pair in Ĝ₋) relies on the true pair sitting
where the model says; how far it may sit elsewhere comes from the fit:

- the 2x2 covariance of ``(Re p, Im p)``, from the roots' joint covariance (``uncertainty.covariance``,
  written by fit-dynamics) when the model has it, else from the per-root ``poles_std``;
- carried to ``(ω, ζ)`` to first order (``J C Jᵀ``, ``J = ∂(ω, ζ)/∂(Re p, Im p)``).

The plants a design is checked on (:func:`perturbed_plants`) move one mode at a time to the four
corners ``ω (1 ± δω)``, ``ζ ± δζ`` and half-way, ``ω (1 ± δω/2)`` at the fitted ζ, with ``δω = max(2 σ_ω / ω, MIN_FREQUENCY_ERROR)`` and
``δζ = max(2 σ_ζ, MIN_DAMPING_ERROR ζ)`` (at most ``MAX_DAMPING_DROP ζ``), and, with several modes, all of them up or all down in
frequency at the lower damping.  The floors say that a fit's statistics are not the whole error:
a stage's modes move by a few % with the load, the temperature, the mounting.

Real poles are not moved: a cancelled real pole that is a little off leaves a non-oscillating tail the
loop's integral action removes at the speed of ``1 - T``; the robustness figure (``1/|T|`` against the
fit's 1-σ error, :mod:`piezo_ident.control.imc.robustness`) covers them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_ident.control.imc.robustness import _roots_covariance, _uncertainty_std
from piezo_ident.errors import ModelError
from piezo_ident.models.dynamics import Dynamics

#: the smallest relative frequency error a mode is checked against (the fit's 2 σ when larger)
MIN_FREQUENCY_ERROR = 0.03
#: the smallest damping error, relative to the mode's damping (the fit's 2 σ when larger)
MIN_DAMPING_ERROR = 0.10
#: the damping is never checked below (1 - this) of the fitted one
MAX_DAMPING_DROP = 0.75
#: how many standard deviations of the fit a mode is moved by
SIGMAS = 2.0


@dataclass(frozen=True)
class Mode:
    """One complex pole pair of D(s) and what the fit says of it.

    Attributes
    ----------
    index : int
        Index in ``dynamics.poles`` of the pole with the positive imaginary part.
    pole : complex
        That pole, in rad/s.
    frequency_rad_s, damping : float
        ``ω = |p|`` and ``ζ = -Re p / |p|``.
    frequency_std, damping_std : float or None
        1-σ of ω (rad/s) and of ζ from the fit, None when the model states none.
    frequency_error, damping_error : float
        The relative frequency error ``δω`` and the absolute damping error ``δζ`` the design is checked against.
    """

    index: int
    pole: complex
    frequency_rad_s: float
    damping: float
    frequency_std: float | None
    damping_std: float | None
    frequency_error: float
    damping_error: float

    @property
    def frequency_hz(self) -> float:
        return self.frequency_rad_s / (2.0 * math.pi)

    @property
    def label(self) -> str:
        return f"{self.frequency_hz:.4g} Hz"

    def to_dict(self) -> dict:
        rel = None if self.frequency_std is None else self.frequency_std / self.frequency_rad_s
        return {"frequency_hz": self.frequency_hz, "damping": self.damping,
                "frequency_std_relative": rel, "damping_std": self.damping_std,
                "checked_frequency_error": self.frequency_error, "checked_damping_error": self.damping_error}


def _pole_covariance(dynamics: Dynamics, index: int) -> np.ndarray | None:
    """2x2 covariance of ``(Re p, Im p)`` of pole ``index``: joint covariance first, else ``poles_std``."""
    joint = _roots_covariance(dynamics)
    if joint is not None:
        labels, matrix = joint
        pos = {tuple(lab): k for k, lab in enumerate(labels)}
        ks = [pos.get(("pole", index, part)) for part in ("re", "im")]
        if None not in ks:
            return matrix[np.ix_(ks, ks)]
    ps, _ = _uncertainty_std(dynamics)
    if ps is None:
        return None
    s = ps[index]
    return np.diag([s.real ** 2, s.imag ** 2])


def find_modes(dynamics: Dynamics, *, min_frequency_error: float = MIN_FREQUENCY_ERROR,
               min_damping_error: float = MIN_DAMPING_ERROR) -> list[Mode]:
    """The complex pole pairs of D(s), slowest first, with the errors a design is checked against.

    Parameters
    ----------
    dynamics : Dynamics
        D(s) with its ``extra`` keys as read from the model (the uncertainty).
    min_frequency_error : float
        Floor of the relative frequency error (default 3 %).
    min_damping_error : float
        Floor of the damping error, relative to ζ (default 10 %).

    Returns
    -------
    list of Mode
    """
    modes = []
    for i, p in enumerate(dynamics.poles):
        if p.imag <= 0:
            continue
        w = abs(p)
        zeta = -p.real / w
        cov = _pole_covariance(dynamics, i)
        f_std = z_std = None
        if cov is not None:
            jac = np.array([[p.real / w, p.imag / w],
                            [-p.imag ** 2 / w ** 3, p.real * p.imag / w ** 3]])
            c = jac @ cov @ jac.T
            f_std, z_std = (float(math.sqrt(max(c[0, 0], 0.0))), float(math.sqrt(max(c[1, 1], 0.0))))
        df = max(SIGMAS * (f_std or 0.0) / w, min_frequency_error)
        # a lower bound on the damping at a quarter of the fitted one: a fit whose damping is that
        # uncertain says nothing a design could rely on anyway, and an undamped corner would not settle
        dz = min(max(SIGMAS * (z_std or 0.0), min_damping_error * zeta), MAX_DAMPING_DROP * zeta)
        modes.append(Mode(index=i, pole=complex(p), frequency_rad_s=float(w), damping=float(zeta),
                          frequency_std=f_std, damping_std=z_std, frequency_error=float(df),
                          damping_error=float(dz)))
    return sorted(modes, key=lambda m: m.frequency_rad_s)


def _pair(frequency_rad_s: float, damping: float) -> complex:
    zeta = min(max(damping, 1e-6), 0.999)
    return complex(-zeta * frequency_rad_s, frequency_rad_s * math.sqrt(1.0 - zeta * zeta))


def with_modes(dynamics: Dynamics, changes: dict) -> Dynamics:
    """D(s) with some modes moved: ``changes = {pole index: (frequency factor, damping)}``, D(0) = 1 kept.

    Raises
    ------
    ModelError
        An index that is not the upper pole of a complex pair.
    """
    poles = dynamics.poles.copy()
    for index, (factor, damping) in changes.items():
        p = poles[index]
        if p.imag <= 0:
            raise ModelError(f"pole {index} of D(s) is not the upper pole of a complex pair")
        partner = int(np.argmin(np.abs(poles - np.conj(p)) + (np.arange(poles.size) == index) * 1e300))
        q = _pair(abs(p) * factor, damping)
        poles[index], poles[partner] = q, q.conjugate()
    return Dynamics(zeros=dynamics.zeros, poles=poles, delay_s=dynamics.delay_s)


@dataclass(frozen=True)
class Perturbed:
    """One plant a design is checked on: a label, the moved modes, and D(s)."""

    label: str
    modes: tuple            # indices into the list of modes that were moved
    dynamics: Dynamics


def perturbed_plants(dynamics: Dynamics, modes: list[Mode]) -> list[Perturbed]:
    """The nominal D(s) and the D(s) with the modes moved over their uncertainty (module docstring).

    Returns
    -------
    list of Perturbed
        The nominal plant first (label ``"nominal"``), then six per mode (four corners, two half-way), then, with several
        modes, all of them at ``ω (1 + δω)`` and all at ``ω (1 - δω)``, at ``ζ - δζ``.
    """
    out = [Perturbed("nominal", (), dynamics)]
    for k, m in enumerate(modes):
        for sf in (1.0, -1.0):
            for sz in (-1.0, 1.0):
                label = (f"mode {m.label} at {100 * sf * m.frequency_error:+.3g} % frequency, "
                         f"damping {m.damping + sz * m.damping_error:.3g}")
                d = with_modes(dynamics, {m.index: (1.0 + sf * m.frequency_error, m.damping + sz * m.damping_error)})
                out.append(Perturbed(label, (k,), d))
            # half-way, at the fitted damping: the loop is not always worst at the corners
            d = with_modes(dynamics, {m.index: (1.0 + 0.5 * sf * m.frequency_error, m.damping)})
            out.append(Perturbed(f"mode {m.label} at {50 * sf * m.frequency_error:+.3g} % frequency", (k,), d))
    if len(modes) > 1:
        for sf in (1.0, -1.0):
            changes = {m.index: (1.0 + sf * m.frequency_error, m.damping - m.damping_error) for m in modes}
            out.append(Perturbed(f"every mode moved {'up' if sf > 0 else 'down'} by its frequency error, at its "
                                 f"lower damping",
                                 tuple(range(len(modes))), with_modes(dynamics, changes)))
    return out
