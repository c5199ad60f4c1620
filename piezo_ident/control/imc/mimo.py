"""The 2x2 IMC: cross terms that cancel the coupling instead of rejecting it (docs/realtime-loop.md, version 2).

The plant in the compensated domain (µm in, µm out) is ``G = [[G_aa, G_ao], [G_oa, G_oo]]`` with the
direct paths ``G_aa = K_a z^-d D_a`` of the SISO design and the linearised cross paths
``G_ao = c_ao z^-d D_ao`` (:mod:`piezo_ident.control.imc.coupling`).  The internal model is all of ``G``;
the IMC filter ``Q`` is chosen so that the nominal closed loop ``G Q`` is diagonal, with the SISO
targets ``T_a = F_a Ĝ₊_a`` on the diagonal.

What is designed, and why
-------------------------
The exact answer ``Q = G⁻¹ diag(T_a, T_o)`` has, off the diagonal, ``Q_ao = -G_aa⁻¹ G_ao Q_oo``: it cannot
be built when ``G_aa`` has a non-minimum-phase zero (``D_y``: +3601 rad/s) or more delay than ``G_ao``.
Write ``G_aa = z^-k A_a Ĝ₋_a`` (``Ĝ₋_a`` the SISO design's invertible part, ``z^-k`` the delay the two
paths share, ``A_a`` what is left of ``Ĝ₊_a``: the all-pass of the outer zeros, any extra delay) and
``G_ao Q_oo = z^-k N/D``.  Every stable causal cross filter ``Q_ao = -Y / Ĝ₋_a`` leaves on axis a,
for a step of the other reference, the residual coupling ``z^-k (N/D - A_a Y)`` (times the step).

- ``Y = N/D`` (the minimum-phase inverse, ``A_a`` left out) leaves ``(1 - A_a) N/D``: a high-pass of
  the coupling transient.  The shared delay is *not* part of it: the sensor's sample of delay is in
  both paths, so ``Q_ao`` needs no advance (inverting the whole ``Ĝ₊_a`` would leave ``1 - Ĝ₊_a``,
  which holds the sensor delay and is about 1.5 times larger on the paper's y axis).
- ``Y = (N + (1 - z^-1) E) / D`` with the polynomial ``E`` chosen to minimise the **peak** of the
  residual step response (a linear programme on the sampled response, :func:`_minimax_numerator`).
  This is what is designed: the coupling peak is what the spec and fig. 9 measure.  For one real outer
  zero ``ζ = 1/β`` of ``G_aa`` the residual obeys ``Σ r_k β^k = W(ζ)`` (the interpolation constraint,
  ``W`` the step response's z-transform of ``N/D``), so no causal stable ``Q_ao`` has a peak below
  ``(1 - β) |W(ζ)|``; the programme reaches it (the least-squares optimum reaches ``(1 - β²) |W(ζ)|``,
  the minimum-phase inverse about 2.9 times the bound on the paper's device).  ``E(1)`` need not be
  zero: the factor ``(1 - z^-1)`` keeps ``Y(1) = N(1)/D(1)``, so the static coupling is cancelled
  exactly.  ``Q_ao`` keeps the order of the minimum-phase inverse (the poles of ``G_ao``, of ``Q_oo``
  and the zeros of ``Ĝ₋_a``); it is stable by construction.

The diagonal of ``G Q`` is then ``T_a (1 - κ)`` with ``κ = G_ao G_oa / (G_aa G_oo)`` (1e-3 .. 1e-2):
``Q_aa`` is the SISO ``Q_a`` divided by ``1 - κ(1)``, and every entry of ``Q`` is scaled so that
``Ĝ(1) Q(1) = I`` exactly (integral action of the 2x2 loop: no static error, no static coupling).
The residual hysteresis of the cross path (the static map is not a line) and any error of the
cross model reach the output as a disturbance, which the loop rejects like any other (``1 - T``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from piezo_ident.control.discrete import DiscreteTF, series
from piezo_ident.control.imc.coupling import CrossPath, LoopRobustness
from piezo_ident.errors import ModelError, PiezoIdentWarning

MIMO_NOTE = ("cross terms Q_ao = -Y/G-_a with the residual coupling peak minimised (linear programme on the "
             "sampled step response); the sensor delay both paths share is not inverted, the outer zeros of "
             "G_aa are not inverted; diagonal Q_a/(1 - kappa(1)); G^(1) Q(1) = I exactly")
#: the linear programme is solved on at most this many samples of the residual step response
MAX_LP_SAMPLES = 20_000


@dataclass(frozen=True)
class CrossDesign:
    """The cross terms of axis ``a`` from the other axis ``o``.

    Attributes
    ----------
    path : CrossPath
        The linearised coupling path ``U_o -> y_a`` (its internal model is ``internal_model``).
    imc_controller : DiscreteTF
        ``Q_ao(z)``: error of ``o`` to a contribution to ``v_a``.
    method : str
        ``'exact'`` (nothing left to cancel: ``G_aa`` has no outer zero or extra delay), ``'minimax'``
        (the linear programme) or ``'least-squares'`` (its fallback).
    residual_peak : float
        Peak of the nominal residual coupling on ``a`` for a unit step of ``o``'s reference.
    residual_bound : float or None
        The lower bound ``(1 - β) |W(ζ)|`` of that peak when ``G_aa`` has exactly one real outer zero.
    """

    path: CrossPath
    imc_controller: DiscreteTF
    method: str
    residual_peak: float
    residual_bound: float | None = None

    @property
    def internal_model(self) -> DiscreteTF:
        return self.path.internal_model

    def to_dict(self) -> dict:
        return {"method": self.method, "residual_peak": self.residual_peak, "residual_bound": self.residual_bound,
                "path": self.path.to_dict()}


def _leading_zeros(b: np.ndarray) -> int:
    scale = float(np.max(np.abs(b))) if b.size else 0.0
    nz = np.flatnonzero(np.abs(b) > 1e-13 * scale) if scale > 0 else np.zeros(0, dtype=int)
    return int(nz[0]) if nz.size else int(b.size)


def _step_response(tf: DiscreteTF, n: int) -> np.ndarray:
    return tf.filter(np.ones(n))


def _minimax_numerator(r0: np.ndarray, columns: np.ndarray) -> tuple[np.ndarray, str]:
    """``E`` minimising ``max_k |r0_k - (C E)_k|``, by linear programme (HiGHS); least squares if it fails."""
    from scipy.optimize import linprog

    n, m = columns.shape
    cost = np.zeros(m + 1)
    cost[-1] = 1.0
    a_ub = np.block([[-columns, -np.ones((n, 1))], [columns, -np.ones((n, 1))]])
    b_ub = np.concatenate([-r0, r0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * (m + 1), method="highs")
    if res.status == 0 and res.x is not None and np.all(np.isfinite(res.x)):
        return np.asarray(res.x[:m]), "minimax"
    e, *_ = np.linalg.lstsq(columns, r0, rcond=None)
    return e, "least-squares"


def _single_outer_zero_bound(a_rest: DiscreteTF, w_num: DiscreteTF) -> float | None:
    """``(1 - β) |W(1/β)|`` when ``A`` is one first-order all-pass ``(z^-1 - β)/(1 - β z^-1)`` (else None)."""
    if a_rest.a.size != 2 or a_rest.b.size != 2 or _leading_zeros(a_rest.b) != 0:
        return None
    beta = -float(a_rest.a[1])
    if not (0.0 < abs(beta) < 1.0):
        return None
    if not math.isclose(float(a_rest.b[0]), -beta, rel_tol=1e-9, abs_tol=1e-12) \
            or not math.isclose(float(a_rest.b[1]), 1.0, rel_tol=1e-9):
        return None
    zeta = 1.0 / beta
    w = complex(w_num.evaluate(np.array([zeta]))[0]) / (1.0 - beta)
    return float((1.0 - abs(beta)) * abs(w))


def design_cross_controller(path: CrossPath, plus: DiscreteTF, minus: DiscreteTF, q_other: DiscreteTF,
                            n_samples: int) -> CrossDesign:
    """``Q_ao`` for the cross path ``U_o -> y_a`` (module docstring).

    Parameters
    ----------
    path : CrossPath
        The linearised coupling path, with its internal model ``Ĝ_ao``.
    plus, minus : DiscreteTF
        ``Ĝ₊_a`` and ``Ĝ₋_a`` of axis a's SISO design (``Ĝ_aa = Ĝ₊_a Ĝ₋_a``).
    q_other : DiscreteTF
        ``Q_oo``, the diagonal IMC filter of the other axis.
    n_samples : int
        Length of the sampled step response the peak is minimised on.

    Returns
    -------
    CrossDesign
    """
    g_ao = path.internal_model
    k = min(_leading_zeros(plus.b), _leading_zeros(g_ao.b))
    w = series(DiscreteTF(g_ao.b[k:], g_ao.a), q_other)           # z^k G_ao Q_oo = N / D
    a_rest = DiscreteTF(plus.b[k:], plus.a)                       # what is left of Ĝ₊_a after the shared delay
    n = int(min(max(n_samples, 64), MAX_LP_SAMPLES))
    s = _step_response(w, n)
    r0 = s - a_rest.filter(s)
    scale = max(float(np.max(np.abs(s))), 1e-300)
    e = np.zeros(0)
    method = "exact"
    if float(np.max(np.abs(r0))) > 1e-12 * scale:
        m = (w.a.size - 1) + (a_rest.b.size - 1) + (a_rest.a.size - 1)
        impulse = np.zeros(n)
        impulse[0] = 1.0
        base = a_rest.filter(DiscreteTF([1.0], w.a).filter(impulse))   # A w^0 / D, impulse response
        columns = np.zeros((n, m))
        for j in range(m):
            columns[j:, j] = base[: n - j]
        e, method = _minimax_numerator(r0, columns)
    p = np.asarray(w.b, dtype=float)
    if e.size:
        de = np.convolve([1.0, -1.0], e)
        size = max(p.size, de.size)
        p = np.pad(p, (0, size - p.size)) + np.pad(de, (0, size - de.size))
    y = DiscreteTF(p, w.a)
    q = DiscreteTF.normalised(-np.convolve(y.b, minus.a), np.convolve(y.a, minus.b))
    residual = s - a_rest.filter(_step_response(y, n))
    if not q.is_stable():  # pragma: no cover - the poles are those of G_ao, Q_oo and the zeros of Ĝ₋_a
        raise ModelError(f"the cross controller from {path.in_axis} to {path.out_axis} came out unstable")
    return CrossDesign(path=path, imc_controller=q, method=method, residual_peak=float(np.max(np.abs(residual))),
                       residual_bound=_single_outer_zero_bound(a_rest, w) if method != "exact" else 0.0)


@dataclass(frozen=True)
class MimoDesign:
    """The 2x2 IMC: scaled diagonal filters and the cross terms of each axis.

    Attributes
    ----------
    diagonal : dict
        ``{axis: Q_aa(z)}``, the SISO ``Q_a`` scaled so that ``Ĝ(1) Q(1) = I``.
    diagonal_scale : dict
        ``{axis: Q_aa / Q_a}`` (``1 / (1 - κ(1))`` up to rounding).
    cross : dict
        ``{(out_axis, in_axis): CrossDesign}``.
    robustness : LoopRobustness or None
    """

    diagonal: dict
    diagonal_scale: dict
    cross: dict
    robustness: LoopRobustness | None = field(default=None, repr=False)

    def controller_tfs(self) -> dict:
        """``{(out, in): Q entry}`` of the whole 2x2 ``Q``."""
        q = {(a, a): tf for a, tf in self.diagonal.items()}
        q.update({key: c.imc_controller for key, c in self.cross.items()})
        return q


def design_mimo(designs: dict, paths: dict, sample_time_s: float, n_samples: int) -> MimoDesign:
    """The 2x2 IMC of two SISO designs and the linearised cross paths between them.

    Parameters
    ----------
    designs : dict
        ``{axis: IMCDesign}`` of both axes (:func:`piezo_ident.control.imc.design.design_imc`).
    paths : dict
        ``{(in_axis, out_axis): CrossPath}`` (:func:`piezo_ident.control.imc.coupling.cross_paths`), not empty.
    sample_time_s : float
    n_samples : int
        Horizon of the step responses (the SISO designs' nominal horizon).

    Returns
    -------
    MimoDesign

    Raises
    ------
    ModelError
        When ``Ĝ(1)`` cannot be inverted (a coupling as strong as the direct paths).
    """
    axes = list(designs)
    g_dc = np.array([[designs[a].internal_model.dc_gain() if a == o else
                      (paths[(o, a)].internal_model.dc_gain() if (o, a) in paths else 0.0) for o in axes]
                     for a in axes])
    if abs(np.linalg.det(g_dc)) <= 1e-6 * abs(np.prod(np.diag(g_dc))):
        raise ModelError("the coupling paths are as strong as the direct paths at DC: the 2x2 internal model "
                         "cannot be inverted; design without cross terms (--decouple off)")
    target = np.linalg.inv(g_dc)
    diagonal, scale = {}, {}
    for i, a in enumerate(axes):
        q = designs[a].imc_controller
        diagonal[a] = DiscreteTF(q.b * (target[i, i] / q.dc_gain()), q.a)
        scale[a] = float(target[i, i] / q.dc_gain())
    cross = {}
    for (o, a), path in paths.items():
        d = design_cross_controller(path, designs[a].noninvertible, designs[a].invertible, diagonal[o], n_samples)
        i, j = axes.index(a), axes.index(o)
        q = d.imc_controller
        dc = q.dc_gain()
        if dc != 0.0 and math.isfinite(dc):
            q = DiscreteTF(q.b * (target[i, j] / dc), q.a)
        cross[(a, o)] = CrossDesign(path=d.path, imc_controller=q, method=d.method, residual_peak=d.residual_peak,
                                    residual_bound=d.residual_bound)
    return MimoDesign(diagonal=diagonal, diagonal_scale=scale, cross=cross)


def warn_if_missed(predicted: dict, target: float | None) -> bool:
    """Warn (PiezoIdentWarning) for each step axis whose predicted coupling peak exceeds ``target``; True if met."""
    if target is None:
        return True
    met = True
    for a, peak in predicted.items():
        if peak > target:
            met = False
            warnings.warn(f"a step on {a} is predicted to move the other axis by {100 * peak:.3g} % of the step "
                          f"at its peak (nominal, on the identified model), more than the {100 * target:.3g} % "
                          f"target", PiezoIdentWarning, stacklevel=3)
    return met
