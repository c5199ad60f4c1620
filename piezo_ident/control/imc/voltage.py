"""The voltage a reference step asks for through Q and the compensator, and the tared hysteresis model.

With a perfect model the IMC loop runs open loop in effect: the compensator input is ``v = Q r``
and the voltage ``U = H⁻¹(v)``.  :func:`voltage_demand` checks that a full-range step stays within
the amplifier's limits, and finds the largest one that does.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.io.modelfile import operating_voltage
from piezo_ident.models.hysteresis import PIModel

#: a full-range step that stays within the voltage limits only below this share of the range is an error
MIN_FEASIBLE_STEP_SHARE = 0.1
#: ... and one that loses less than this share of the range to the limits is not worth a warning: the
#: full-range step aims exactly at the output of the upper limit, so the last µV of overshoot crosses it
NEGLIGIBLE_STEP_LOSS = 1e-3


@dataclass(frozen=True)
class VoltageDemand:
    """The voltage a full-range step asks for through Q and the compensator (nominal, no saturation).

    Attributes
    ----------
    step_um : float
        The full-range step (rest output to the output at the upper voltage limit, loading curve).
    peak_v_um, trough_v_um : float
        Extremes of the compensator input v during that step.
    peak_u_v, trough_u_v : float
        Extremes of the voltage U.
    voltage_limits_v : tuple
    max_step_um : float
        The largest step (same sign) that stays within the limits.
    within_limits : bool
    """

    step_um: float
    peak_v_um: float
    trough_v_um: float
    peak_u_v: float
    trough_u_v: float
    voltage_limits_v: tuple
    max_step_um: float
    within_limits: bool

    def to_dict(self) -> dict:
        return {"full_range_step_um": self.step_um, "peak_v_um": self.peak_v_um, "trough_v_um": self.trough_v_um,
                "peak_u_v": self.peak_u_v, "trough_u_v": self.trough_u_v,
                "voltage_limits": list(self.voltage_limits_v), "max_step_um": self.max_step_um,
                "within_limits": bool(self.within_limits)}



def voltage_demand(q: DiscreteTF, hysteresis: PIModel, compensator: PIModel, voltage_limits_v: tuple,
                   n_samples: int) -> VoltageDemand:
    """Peak voltage of a full-range step through Q and the compensator (nominal loop: v = Q r).

    Parameters
    ----------
    q : DiscreteTF
        The IMC filter.
    hysteresis, compensator : PIModel
        The axis model (V -> µm) and its inverse (µm -> V).
    voltage_limits_v : tuple
        ``(low, high)`` in V.
    n_samples : int
        Length of the step simulated (long enough for Q to settle).

    Returns
    -------
    VoltageDemand
        For the step from the rest output (at the operating voltage,
        :func:`piezo_ident.io.modelfile.operating_voltage`) to the output at the upper limit.
    """
    lo, hi = (float(v) for v in voltage_limits_v)
    u_op = operating_voltage((lo, hi))
    rest = float(hysteresis.output(np.array([u_op]), apply_delay=False)[0])
    top = float(hysteresis.output(np.array([u_op, hi]), apply_delay=False)[-1])
    step = top - rest
    qs = q.filter(np.ones(int(n_samples)))

    def volts(scale: float):
        v = rest + scale * qs
        u = compensator.output(np.concatenate([[rest], v]))[1:]
        return v, u

    v, u = volts(step)
    tol = 1e-9 * max(abs(lo), abs(hi))
    within = bool(u.max() <= hi + tol and u.min() >= lo - tol)
    if within:
        max_step = step
    else:
        a, b = 0.0, 1.0
        for _ in range(50):
            mid = 0.5 * (a + b)
            _, um = volts(mid * step)
            if um.max() <= hi + tol and um.min() >= lo - tol:
                a = mid
            else:
                b = mid
        max_step = a * step
    return VoltageDemand(step_um=step, peak_v_um=float(v.max()), trough_v_um=float(v.min()),
                         peak_u_v=float(u.max()), trough_u_v=float(u.min()), voltage_limits_v=(lo, hi),
                         max_step_um=float(max_step), within_limits=within)


def tared(hysteresis: PIModel, u_rest_v: float = 0.0) -> PIModel:
    """The hysteresis model measured from its output at rest at ``u_rest_v`` (its offset lowered by that output).

    The compensator is the inverse of this model, so that its input v is the deflection from rest
    and v = 0 asks for ``u_rest_v`` (the operating voltage, :func:`piezo_ident.io.modelfile.operating_voltage`:
    0 V on the paper's ±10 V amplifiers).  The six-line loop (docs/realtime-loop.md) starts its filters at zero, i.e.
    at v = 0: with the inverse of the untared model a sensor that reads -100 µm at 0 V would make
    the first sample ask for the voltage that reads 0 µm (32 V on the paper's device), saturate
    and recover slowly.  Tared, the rest reading is a constant output disturbance that the loop
    sees from its first sample (``m_0 - yhat_0 = rest``), so it starts bumplessly and still
    tracks references in the sensor's own coordinates with no static error.

    Parameters
    ----------
    hysteresis : PIModel
        Its initial state the one at rest at ``u_rest_v`` (:meth:`PIModel.at_rest`).
    u_rest_v : float
        The voltage it rests at, V.

    Returns
    -------
    PIModel
    """
    rest = float(hysteresis.output(np.array([float(u_rest_v)]), apply_delay=False)[0])
    return replace(hysteresis, offset=hysteresis.offset - rest)

