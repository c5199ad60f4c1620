"""A design checked on the plants its model may be wrong about: the IMC loop against a perturbed D(s).

:func:`loop_step_response` runs the IMC loop of paper fig. 8 with the designed ``Q(z)`` and internal
model ``Ĝ(z)`` against a *true* linear plant ``K z^-d D_true(s)`` (the hysteresis compensated
exactly, no saturation, no noise), the way the real-time target runs it: ``Q`` and ``Ĝ`` as the
difference equations of CONTROLLER.json, the plant as the ZOH state space of
:meth:`piezo_ident.models.dynamics.Dynamics.state_space` with the sensor read before the new input.
The closed loop is not multiplied out into one polynomial: with a filter of order 5 and two modes
that polynomial has degree 20 and poles within 1 % of the unit circle, and its coefficients no
longer say where the poles are.

:func:`check_design` judges one design on a list of plants (:func:`piezo_ident.control.imc.modes.perturbed_plants`):
every loop must settle within ``(1 + tolerance)`` of the spec in its band, with at most
``max_overshoot`` of overshoot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.control.imc.factor import internal_model_tf
from piezo_ident.control.imc.filter import MAX_HORIZON_SAMPLES
from piezo_ident.control.settling import finite_or_none, step_metrics
from piezo_ident.models.dynamics import Dynamics

#: a robust design's loops may settle this much later than the spec: half the validation's default 10 %, the
#: other half left to what the check does not model (the hysteresis compensation, noise, whole samples)
ROBUST_TOLERANCE = 0.05
#: ... and overshoot by at most this much of the step
MAX_OVERSHOOT = 0.05


@njit(inline="always", cache=True)
def _difference_equation(b, a, x, y, k, first):  # pragma: no cover - compiled
    """``y_k = sum_{i >= first} b_i x_{k-i} - sum_{i >= 1} a_i y_{k-i}`` (``a_0 = 1``; samples before 0 are 0)."""
    acc = 0.0
    for i in range(first, b.size):
        if k - i >= 0:
            acc += b[i] * x[k - i]
    for i in range(1, a.size):
        if k - i >= 0:
            acc -= a[i] * y[k - i]
    return acc


@njit(cache=True)
def _imc_step(qb, qa, gb, ga, pa, pb, pc, pd, gain, delay, n):  # pragma: no cover - compiled
    """Unit reference step through the IMC loop (Q, Ĝ difference equations) against a state-space plant."""
    y = np.zeros(n)
    v = np.zeros(n)
    yh = np.zeros(n)
    e = np.zeros(n)
    nx = pa.shape[0]
    x = np.zeros(nx)
    xn = np.zeros(nx)
    h_prev = 0.0
    for k in range(n):
        acc = pd * h_prev
        for i in range(nx):
            acc += pc[i] * x[i]
        y[k] = gain * acc
        yh[k] = _difference_equation(gb, ga, v, yh, k, 1)
        e[k] = 1.0 - (y[k] - yh[k])
        v[k] = _difference_equation(qb, qa, e, v, k, 0)
        h = v[k - delay] if k >= delay else 0.0
        for i in range(nx):
            s = pb[i] * h
            for j in range(nx):
                s += pa[i, j] * x[j]
            xn[i] = s
        for i in range(nx):
            x[i] = xn[i]
        h_prev = h
    return y


@dataclass(frozen=True)
class TruePlant:
    """A true linear plant ``K z^-d D(s)`` ready to simulate: its state space and its slowest time constant."""

    label: str
    dynamics: Dynamics
    static_gain: float
    delay_samples: int
    sample_time_s: float
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    slowest_s: float

    @classmethod
    def build(cls, label: str, dynamics: Dynamics, static_gain: float, delay_samples: int,
              sample_time_s: float) -> "TruePlant":
        if dynamics.poles.size:
            a, b, c, d = dynamics.state_space(sample_time_s)
        else:
            a, b, c, d = np.zeros((0, 0)), np.zeros(0), np.zeros(0), float(dynamics.gain)
        slow = float(np.max(-1.0 / dynamics.poles.real)) if dynamics.poles.size else 0.0
        return cls(label=label, dynamics=dynamics, static_gain=float(static_gain), delay_samples=int(delay_samples),
                   sample_time_s=float(sample_time_s), a=np.ascontiguousarray(a, dtype=np.float64),
                   b=np.ascontiguousarray(b, dtype=np.float64), c=np.ascontiguousarray(c, dtype=np.float64),
                   d=float(d), slowest_s=slow)


def loop_step_response(q: DiscreteTF, g: DiscreteTF, plant: TruePlant, n: int) -> np.ndarray:
    """The sensor samples of the IMC loop for a unit reference step at ``k = 0``, against ``plant``.

    Parameters
    ----------
    q, g : DiscreteTF
        ``Q(z)`` and the internal model ``Ĝ(z)`` (strictly causal).
    plant : TruePlant
        The plant the loop runs against.
    n : int
        Samples.

    Returns
    -------
    ndarray, shape (n,)
        ``m_k`` at ``t = kT``; with ``plant`` equal to the model it is the nominal ``Q Ĝ`` step response.
    """
    return _imc_step(q.b, q.a, g.b, g.a, plant.a, plant.b, plant.c, plant.d, plant.static_gain,
                     plant.delay_samples, int(n))


@dataclass(frozen=True)
class CaseResult:
    """One loop of a check: which plant, its settling time (s, inf when it does not settle) and overshoot."""

    label: str
    settling_time_s: float
    overshoot: float

    def to_dict(self) -> dict:
        return {"plant": self.label, "settling_time": finite_or_none(self.settling_time_s),
                "overshoot": self.overshoot}


@dataclass(frozen=True)
class Check:
    """A design judged on its plants.

    Attributes
    ----------
    cases : tuple of CaseResult
        Nominal first.
    robust : bool
        Every loop within ``(1 + tolerance)`` of the spec and ``max_overshoot``.
    worst_settling_time_s, worst_overshoot : float
    worst_label : str
        The plant of the slowest loop (of the largest overshoot when none is slower than the spec).
    """

    cases: tuple
    robust: bool
    worst_settling_time_s: float
    worst_overshoot: float
    worst_label: str

    def to_dict(self) -> dict:
        return {"robust": bool(self.robust), "worst_settling_time": finite_or_none(self.worst_settling_time_s),
                "worst_overshoot": self.worst_overshoot, "worst_plant": self.worst_label,
                "cases": [c.to_dict() for c in self.cases]}


def horizon_samples(settling_time_s: float, sample_time_s: float, plants, q: DiscreteTF) -> int:
    """Samples to judge the loops on: 5 spec lengths, or 12 of the slowest time constant of a plant or of Q."""
    slow = max((p.slowest_s for p in plants), default=0.0)
    qp = q.poles()
    if qp.size:
        r = float(np.max(np.abs(qp)))
        if 0 < r < 1:
            slow = max(slow, -sample_time_s / math.log(r))
    t = max(5.0 * settling_time_s, 12.0 * slow)
    return int(min(max(64, math.ceil(t / sample_time_s) + 1), MAX_HORIZON_SAMPLES // 10))


def check_design(q: DiscreteTF, g: DiscreteTF, plants, settling_time_s: float, sample_time_s: float, band: float,
                 *, tolerance: float = ROBUST_TOLERANCE, max_overshoot: float = MAX_OVERSHOOT,
                 stop_early: bool = False) -> Check:
    """Run the IMC loop of ``q`` and ``g`` against every plant and judge it (module docstring).

    Parameters
    ----------
    q, g : DiscreteTF
        ``Q(z)`` and ``Ĝ(z)``.
    plants : sequence of TruePlant
        The nominal plant first, then the perturbed ones.
    settling_time_s, sample_time_s, band : float
        The spec, T in s, the band (fraction of the step).
    tolerance, max_overshoot : float
        How much later than the spec a loop may settle (fraction of the spec) and how much it may overshoot.
    stop_early : bool
        Stop at the first loop that fails (for searches; the result then lists the loops run).

    Returns
    -------
    Check
    """
    n = horizon_samples(settling_time_s, sample_time_s, plants, q)
    limit = (1.0 + tolerance) * settling_time_s
    cases = []
    ok = True
    for plant in plants:
        y = loop_step_response(q, g, plant, n)
        if not np.all(np.isfinite(y)) or np.max(np.abs(y)) > 1e6:
            res = CaseResult(plant.label, math.inf, math.inf)
        else:
            m = step_metrics(y, sample_time_s, band=band, final=1.0)
            # a loop still moving at the end of the horizon (a pole on or beyond the unit circle) has not settled
            tail = y[-max(2, n // 20):]
            st = m.settling_time_s if np.max(np.abs(tail - 1.0)) <= band else math.inf
            res = CaseResult(plant.label, float(st), float(m.overshoot))
        cases.append(res)
        if not (res.settling_time_s <= limit and res.overshoot <= max_overshoot):
            ok = False
            if stop_early:
                break
    slowest = max(cases, key=lambda c: c.settling_time_s)
    largest = max(cases, key=lambda c: c.overshoot)
    worst = slowest if slowest.settling_time_s > limit or largest.overshoot <= max_overshoot else largest
    return Check(cases=tuple(cases), robust=ok, worst_settling_time_s=slowest.settling_time_s,
                 worst_overshoot=largest.overshoot, worst_label=worst.label)


def true_plants(perturbed, static_gain: float, delay_samples: int, sample_time_s: float) -> list[TruePlant]:
    """:class:`TruePlant` of each :class:`piezo_ident.control.imc.modes.Perturbed` plant."""
    return [TruePlant.build(p.label, p.dynamics, static_gain, delay_samples, sample_time_s) for p in perturbed]


def nominal_model(plant: TruePlant) -> DiscreteTF:
    """The internal model of a plant (for tests: the loop against its own model is the nominal one)."""
    return internal_model_tf(plant.dynamics, plant.sample_time_s, static_gain=plant.static_gain,
                             delay_samples=plant.delay_samples)
