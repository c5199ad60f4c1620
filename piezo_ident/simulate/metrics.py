"""Step-response metrics of a closed-loop run: settling, static error, overshoot, coupling.

Every metric is computed on one *segment*: from the sample where a step is
applied (to the reference or to the output disturbance of one axis) to the
next change.  The signal is the true deflection
(:attr:`piezo_ident.simulate.loop.ClosedLoopResult.y_true`, the plant output plus the
disturbance, without the sensor noise that the controller nevertheless sees)
unless ``signal='measured'`` asks for the sensor samples.

Definitions (``s`` the step size, ``T`` the sample time, tail = the last
``tail_fraction`` of the segment, at least one sample):

- final value ``y_f`` = mean of the tail; static error = ``y_f - r_f``;
- settling time = time from the step to the first sample after the last one
  outside ``y_f ± band·|s|`` (0 when none is outside; ``inf`` when the
  signal is still outside in the tail: it did not settle in the segment);
- overshoot = largest excursion beyond ``y_f`` in the step's direction, in % of ``|s|``;
  undershoot = largest excursion against the step's direction from the level
  just before it (the all-pass factor of a non-minimum-phase plant makes one);
- disturbance steps: the peak deviation ``max |y - r|`` instead of the overshoot;
- coupling (reference steps, every other axis with a constant reference): peak of
  ``|y_other - r_other|`` in the segment and its tail mean, in µm and as a
  ratio of ``|s|`` (paper section IV-D: at most 0.3/23 and about 0.5/11), per other
  axis (``coupling``) and, in the scalar fields, that of the axis moved most.

Any number of axes: the axes are the keys of the run's signals.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from piezo_ident.control.settling import band_settling_time
from piezo_ident.errors import InputError



@dataclass(frozen=True)
class StepEvent:
    """One step applied in an experiment.

    Attributes
    ----------
    axis : str
        The axis whose reference (or output disturbance) steps.
    kind : str
        ``'reference'`` or ``'disturbance'``.
    start, stop : int
        Sample index of the step and the end of its segment (exclusive).
    size_um : float
        Step size in µm (signed).
    """

    axis: str
    kind: str
    start: int
    stop: int
    size_um: float


@dataclass(frozen=True)
class StepMetrics:
    """The metrics of one step (see the module docstring for the definitions).

    Times in s, levels in µm, ``overshoot_pct``/``undershoot_pct`` in % of the step
    (reference steps only), ``peak_deviation_um`` the largest ``|y - r|`` after a
    disturbance step (disturbances only), ratios as fractions of the step.
    Coupling fields are ``nan`` when the other axis is not at a constant
    reference during the segment, and for disturbances.
    """

    axis: str
    kind: str
    step_time_s: float
    size_um: float
    band: float
    settling_time_s: float
    static_error_um: float
    overshoot_pct: float
    undershoot_pct: float
    peak_deviation_um: float
    coupling_peak_um: float
    coupling_peak_ratio: float
    static_coupling_um: float
    static_coupling_ratio: float
    coupling: dict = field(default_factory=dict)

    @property
    def settled(self) -> bool:
        return math.isfinite(self.settling_time_s)

    def to_dict(self) -> dict:
        """As plain JSON values (``inf``/``nan`` become ``None``)."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def settling_time(y: np.ndarray, step_size: float, band: float, sample_time_s: float,
                  tail_fraction: float = 0.1) -> tuple[float, float]:
    """Settling time of a step response and its final value.

    Parameters
    ----------
    y : numpy.ndarray, shape (n,)
        The response from the step sample on (``y[0]`` is read at the step).
    step_size : float
        Size of the step (its magnitude sets the band).
    band : float
        Relative half-width of the band (0.05 for the 5 % band).
    sample_time_s : float
    tail_fraction : float
        Part of the segment averaged for the final value.

    Returns
    -------
    settling_time_s : float
        ``(k + 1) T`` for ``k`` the last sample outside ``final ± band·|step_size|``: the
        first sample the sensor sees inside for good, whole samples only; 0 when no sample
        is outside; ``inf`` when that last sample lies in the tail (a noisy signal that
        leaves the band in the tail has not settled in the segment).
    final_um : float
        Mean of the tail.

    Notes
    -----
    :func:`piezo_ident.control.settling.band_settling_time` in whole samples, the one settling
    time of the project.  The design's :func:`piezo_ident.control.settling.step_metrics`, which
    picks τ, asks it another question on another signal: a noise-free computed response, its
    final value the exact static gain, the time interpolated linearly to the band crossing
    between samples ``k`` and ``k + 1`` (a continuous function of τ for the bisection), ``inf``
    only when the last sample is outside.  On the same samples and final value, when both are
    finite, ``step_metrics <= this < step_metrics + T`` (the validation's limit adds half a
    sample to ``(1 + tolerance) · spec`` only to keep whole-sample times off float rounding).
    Using the interpolated time here would move every reported time by up to a sample; using
    whole samples there would make τ a step function of the spec.
    """
    y = np.asarray(y, dtype=float)
    if y.size < 2:
        raise InputError("a step segment needs at least two samples")
    n_tail = max(1, int(round(tail_fraction * y.size)))
    final = float(np.mean(y[-n_tail:]))
    return band_settling_time(y, final, band * abs(step_size), sample_time_s, tail_samples=n_tail), final


def step_metrics(result, event: StepEvent, *, band: float = 0.05, signal: str = "true",
                 tail_fraction: float = 0.1) -> StepMetrics:
    """Metrics of one step of a closed-loop run.

    Parameters
    ----------
    result : ClosedLoopResult
    event : StepEvent
    band : float
        Relative settling band (0.05 = 5 %).
    signal : {'true', 'measured'}
        The true deflection (default) or the sensor samples.
    tail_fraction : float

    Returns
    -------
    StepMetrics
    """
    if signal not in ("true", "measured"):
        raise InputError(f"signal must be 'true' or 'measured', not {signal!r}")
    ys = result.y_true if signal == "true" else result.m
    ts = result.sample_time_s
    seg = slice(event.start, event.stop)
    y = ys[event.axis][seg]
    size = float(event.size_um)
    if size == 0.0:
        raise InputError("a step of size 0 has no metrics")
    t_s, final = settling_time(y, size, band, ts, tail_fraction)
    r_final = float(result.r[event.axis][event.stop - 1])
    sign = math.copysign(1.0, size)
    over = under = peak_dev = math.nan
    if event.kind == "reference":
        over = max(0.0, float(np.max(sign * (y - final)))) / abs(size) * 100.0
        under = max(0.0, float(np.max(-sign * (y - y[0])))) / abs(size) * 100.0
    else:
        peak_dev = float(np.max(np.abs(y - result.r[event.axis][seg])))
    coupling = coupling_of(result, event, ys, tail_fraction) if event.kind == "reference" else {}
    worst = max(coupling, key=lambda o: coupling[o][0], default=None)
    c_peak, c_static = coupling[worst] if worst is not None else (math.nan, math.nan)
    return StepMetrics(axis=event.axis, kind=event.kind, step_time_s=event.start * ts, size_um=size, band=band,
                       settling_time_s=t_s, static_error_um=final - r_final, overshoot_pct=over,
                       undershoot_pct=under, peak_deviation_um=peak_dev, coupling_peak_um=c_peak, coupling_peak_ratio=c_peak / abs(size),
                       static_coupling_um=c_static, static_coupling_ratio=c_static / abs(size),
                       coupling={o: {"peak_um": p, "static_um": st, "peak_ratio": p / abs(size)}
                                 for o, (p, st) in coupling.items()})


def coupling_of(result, event: StepEvent, ys: dict, tail_fraction: float = 0.1) -> dict:
    """``{other axis: (peak |y - r| µm, tail mean of y - r µm)}`` over a step's segment.

    Only the axes that hold one reference, without output disturbance, from the sample before the step to
    the end of its segment (a moving axis's deviation is its own tracking, not coupling).
    """
    seg = slice(event.start, event.stop)
    around = slice(max(event.start - 1, 0), event.stop)
    out = {}
    for other in result.r:
        if other == event.axis:
            continue
        r_other = result.r[other][around]
        if np.all(r_other == r_other[0]) and np.all(result.d[other][around] == 0.0):
            dev = ys[other][seg] - result.r[other][seg]
            n_tail = max(1, int(round(tail_fraction * dev.size)))
            out[other] = (float(np.max(np.abs(dev))), float(np.mean(dev[-n_tail:])))
    return out
