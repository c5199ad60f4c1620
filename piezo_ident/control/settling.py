"""Settling time and the other metrics of a sampled step response.

:func:`step_metrics` measures a computed (noise-free) step response: the IMC design bisects its
filter time constant on it.  :mod:`piezo_ident.simulate.metrics` measures closed-loop runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_ident.errors import ModelError


@dataclass(frozen=True)
class StepMetrics:
    """Metrics of one step response, as fractions of the step size.

    Attributes
    ----------
    settling_time_s : float
        Last time the response is outside ``± band · |step|`` of the final value,
        interpolated linearly between samples (``inf`` when it never settles in the record).
    overshoot, undershoot : float
        Peak beyond the final value, and peak in the wrong direction before the
        step, as fractions of the step (0 when absent).
    static_error : float
        ``|reference - final| / |step|``.
    final_value : float
        The final value used (same unit as the response).
    band : float
        The settling band (fraction of the step).
    """

    settling_time_s: float
    overshoot: float
    undershoot: float
    static_error: float
    final_value: float
    band: float

    def to_dict(self) -> dict:
        return {"settling_time": finite_or_none(self.settling_time_s), "overshoot": self.overshoot,
                "undershoot": self.undershoot, "static_error": self.static_error,
                "final_value": self.final_value, "band": self.band}


def finite_or_none(x: float):
    """``float(x)``, or None when it is not finite (JSON has no inf)."""
    return float(x) if math.isfinite(x) else None


def step_metrics(response, sample_time_s: float, *, band: float = 0.05, reference: float = 1.0,
                 initial: float = 0.0, final: float | None = None, step_index: int = 0) -> StepMetrics:
    """Settling time, overshoot, undershoot and static error of a sampled step response.

    Parameters
    ----------
    response : array_like, shape (N,)
        Samples ``y_k`` at ``t = kT``; the reference steps at sample ``step_index``.
    sample_time_s : float
        Sample time T in s.
    band : float
        Settling band, a fraction of the step size (0.05: the paper's 5 %).
    reference : float
        The reference after the step (for the static error).
    initial : float
        The level before the step.
    final : float, optional
        The final value the band is centred on; the mean of the last 5 % of the
        record (at least one sample) when omitted.
    step_index : int
        Sample at which the reference steps; times are counted from it.

    Returns
    -------
    StepMetrics

    Notes
    -----
    The settling time is ``(k + f) T``, ``k`` the last sample (counted from ``step_index``)
    outside ``final ± band·|step|`` and ``f`` in [0, 1] the linear interpolation to the
    band edge between ``y_k`` and ``y_{k+1}``; ``inf`` only when the last sample is outside.
    Interpolating makes it a continuous function of the filter's τ, which the design
    bisects on.  :func:`piezo_ident.simulate.metrics.settling_time` (used by the closed-loop
    validation) reports whole samples instead, ``(k + 1) T``, with the final value the
    mean of a 10 % tail and ``inf`` whenever the last outside sample lies in that tail: on
    the same samples and final value, when both are finite,
    ``this <= metrics.settling_time < this + T``.
    """
    y = np.asarray(response, dtype=float).ravel()
    if y.size < 2:
        raise ModelError("a step response needs at least two samples")
    step = float(reference) - float(initial)
    if step == 0.0:
        raise ModelError("a step response needs a non-zero step")
    if final is None:
        tail = max(1, y.size // 20)
        final = float(np.mean(y[-tail:]))
    y = y[step_index:]
    width = band * abs(step)
    dev = y - final
    outside = np.flatnonzero(np.abs(dev) > width)
    if outside.size == 0:
        ts = 0.0
    elif outside[-1] == y.size - 1:
        ts = math.inf
    else:
        k = int(outside[-1])
        edge = final + math.copysign(width, dev[k])
        frac = (y[k] - edge) / (y[k] - y[k + 1]) if y[k] != y[k + 1] else 0.0
        ts = (k + min(max(frac, 0.0), 1.0)) * sample_time_s
    sign = math.copysign(1.0, step)
    rel = (y - float(initial)) * sign / abs(step)  # 0 before, 1 at the reference
    fin = (final - float(initial)) * sign / abs(step)
    overshoot = max(0.0, float(np.max(rel)) - fin)
    undershoot = max(0.0, -float(np.min(rel)))
    return StepMetrics(settling_time_s=float(ts), overshoot=overshoot, undershoot=undershoot,
                       static_error=abs(float(reference) - final) / abs(step), final_value=float(final),
                       band=float(band))

