"""Settling time and the other metrics of a sampled step response.

:func:`band_settling_time` is the one definition of a settling time in the project: the last
time a sampled response is outside a band around its final value.  Two callers ask it two
questions:

- the IMC design (:func:`step_metrics`, on a computed, noise-free response) interpolates to the
  band crossing between samples, so that the time is a continuous function of the filter's τ,
  which the design bisects on;
- the closed-loop validation (:func:`piezo_ident.simulate.metrics.settling_time`, on simulated
  sensor or true samples) counts whole samples, the first sample the sensor sees inside for
  good, and treats a response that leaves the band in its averaging tail as not settled.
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


def band_settling_time(y, final: float, half_width: float, sample_time_s: float, *, interpolate: bool = False,
                       tail_samples: int = 1) -> float:
    """Settling time of a sampled response: the last time it is outside ``final ± half_width``.

    Parameters
    ----------
    y : array_like, shape (N,)
        Samples ``y_k`` at ``t = kT`` from the step on (``y[0]`` is read at the step).
    final : float
        The final value the band is centred on (same unit as ``y``).
    half_width : float
        Half-width of the band (same unit as ``y``): ``band · |step|``.
    sample_time_s : float
        Sample time T in s.
    interpolate : bool
        False (whole samples): ``(k + 1) T`` for ``k`` the last sample outside the band, the first
        sample inside for good.  True: ``(k + f) T`` with ``f`` in [0, 1] the linear
        interpolation to the band edge between ``y_k`` and ``y_{k+1}``, a continuous function of
        the response.
    tail_samples : int
        The response has not settled (``inf``) when the last sample outside lies among its last
        ``tail_samples`` samples; 1: only when the very last sample is outside.

    Returns
    -------
    float
        In s; 0 when no sample is outside, ``inf`` when the response has not settled.

    Notes
    -----
    On the same samples, final value and band, and when both are finite,
    ``interpolated <= whole samples < interpolated + T``: both count from the same last sample
    outside, and ``f <= 1``.
    """
    y = np.asarray(y, dtype=float).ravel()
    dev = y - final
    outside = np.flatnonzero(np.abs(dev) > half_width)
    if outside.size == 0:
        return 0.0
    k = int(outside[-1])
    if k >= y.size - max(1, int(tail_samples)):
        return math.inf
    if not interpolate:
        return (k + 1) * sample_time_s
    edge = final + math.copysign(half_width, dev[k])
    frac = (y[k] - edge) / (y[k] - y[k + 1]) if y[k] != y[k + 1] else 0.0
    return (k + min(max(frac, 0.0), 1.0)) * sample_time_s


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
    The settling time is :func:`band_settling_time` interpolated between samples (counted
    from ``step_index``, band ``final ± band·|step|``), ``inf`` only when the last sample is
    outside: a continuous function of the filter's τ, which the design bisects on.
    :func:`piezo_ident.simulate.metrics.settling_time` (the closed-loop validation) asks the
    same function for whole samples, with the final value the mean of a 10 % tail and ``inf``
    whenever the last outside sample lies in that tail: on the same samples and final value,
    when both are finite, ``this <= metrics.settling_time < this + T``.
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
    ts = band_settling_time(y, final, band * abs(step), sample_time_s, interpolate=True)
    sign = math.copysign(1.0, step)
    rel = (y - float(initial)) * sign / abs(step)  # 0 before, 1 at the reference
    fin = (final - float(initial)) * sign / abs(step)
    overshoot = max(0.0, float(np.max(rel)) - fin)
    undershoot = max(0.0, -float(np.min(rel)))
    return StepMetrics(settling_time_s=float(ts), overshoot=overshoot, undershoot=undershoot,
                       static_error=abs(float(reference) - final) / abs(step), final_value=float(final),
                       band=float(band))

