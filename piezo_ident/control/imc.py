"""Internal-model control (IMC) design per axis, from a settling-time spec (paper section IV-C, fig. 8, eq. 9-10).

With the hysteresis compensated by its exact inverse, each axis is the linear
system ``G = K D`` (paper eq. 7, ``K = 1`` by construction).  The IMC loop of
fig. 8 puts a model ``Ĝ`` in parallel with the plant and feeds the difference
back through ``Q``; with a perfect model the closed loop is ``T = Q Ĝ``, open
loop in effect, and for any model error the loop stays stable as long as the
multiplicative error stays below ``1 / |T|`` (small-gain theorem on eq. 9).

Where the design is done, and why
---------------------------------
The design is done **in discrete time**, on the internal model the real-time
target runs.  ``Ĝ(z)`` is ``K D(s)`` sampled with the project's sensor
convention (:meth:`piezo_ident.models.dynamics.Dynamics.sensor_tf`: ZOH, the sensor
sample ``m_k`` is read before ``U_k`` is applied, so ``Ĝ`` is strictly causal,
``b[0] == 0``), times ``z^-d`` for a hysteresis delay of ``d`` samples.  The
designed ``Q(z)`` then gives the nominal closed loop ``T(z) = F(z) Ĝ₊(z)``
exactly, at the samples the target sees, with no discretisation error to
argue about; a continuous design discretised afterwards (Tustin, ZOH) would not
give ``Q Ĝ = F D₊`` exactly and can move the zeros that were cancelled.

``design='full'`` (default)
    ``Ĝ = Ĝ₊ Ĝ₋``.  ``Ĝ₊`` holds what must not be inverted: the ``z^-1`` of the
    sensor convention and any delay, every sampled zero outside the unit circle
    (the image of a non-minimum-phase zero of D(s), or a sampling zero) as a
    discrete all-pass factor ``(1 - ζ z^-1) / (1 - z^-1 / ζ̄)``, and, replaced by
    their static gain ``(1 - ζ z^-1) / (1 - ζ)``, zeros too close to the unit
    circle or in the left half of the z-plane (inverting those makes ``Q``
    ring at up to the Nyquist frequency).  ``Ĝ₊(1) = 1``.  ``Q = F / Ĝ₋``.
``design='static'``
    The paper's choice (eq. 10): ``Q = F / K``; the poles of D stay in the loop.

The filter ``F(z) = ((1 - α) / (1 - α z^-1))^n``, ``α = exp(-T/τ)``, is the
step-invariant image of ``1 / (τs + 1)^n`` advanced by one sample (the sample
that ``Ĝ₊``'s ``z^-1`` delays again): for ``n = 1`` and a minimum-phase plant
the nominal response at ``t = kT`` is exactly ``1 - exp(-kT/τ)``.  The order
``n`` is the relative degree of ``D₋(s)`` (at least 1, the paper's first-order
behaviour), so that the continuous counterpart ``F / D₋`` is proper; zeros above the
Nyquist frequency do not count (:func:`filter_order`).  ``F(1)``
is 1 and the numerator of ``Q`` is scaled so that ``Q(1) Ĝ(1) = 1`` to
rounding: no static error.

``τ`` comes from the spec: for the full design the largest ``τ`` whose nominal
closed loop ``F Ĝ₊`` (sampled step response, settling time = last time outside
``± band`` of the final value, interpolated between samples) settles within
the spec; for the static design the paper's first-order rule
``τ = t_s / ln(1 / band)`` (20 ms in the 5 % band: ``τ ≈ 20/3`` ms).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from piezo_ident.control.controller import AxisController, Controller, DiscreteTF
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.io.modelfile import (axis_sample_time, check_model, delay_in_samples, get_section, hysteresis_delay_s,
                                      model_sample_time, operating_voltage, section_sample_time, voltage_limits)

DESIGNS = ("full", "static")
#: a settling time shorter than this many sample periods is refused
MIN_SETTLING_SAMPLES = 10
MAX_HORIZON_SAMPLES = 2_000_000
#: sampled zeros with a modulus above this are not inverted (on or too close to the unit circle)
UNIT_CIRCLE_RADIUS = 0.99
#: sampled zeros in the left half of the z-plane with a modulus above this make Q ring: not inverted
RINGING_RADIUS = 0.2
#: a full-range step that stays within the voltage limits only below this share of the range is an error
MIN_FEASIBLE_STEP_SHARE = 0.1
#: ... and one that loses less than this share of the range to the limits is not worth a warning: the
#: full-range step aims exactly at the output of the upper limit, so the last µV of overshoot crosses it
NEGLIGIBLE_STEP_LOSS = 1e-3

_DOMAIN_NOTE = ("designed in discrete time on the sampled internal model (ZOH, sensor read before the new "
                "input), so the nominal closed loop is exactly F(z) Ĝ₊(z) at the samples the target runs")


# --------------------------------------------------------------------------- step metrics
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
        return {"settling_time": _finite_or_none(self.settling_time_s), "overshoot": self.overshoot,
                "undershoot": self.undershoot, "static_error": self.static_error,
                "final_value": self.final_value, "band": self.band}


def _finite_or_none(x: float):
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


# --------------------------------------------------------------------------- result objects
@dataclass(frozen=True)
class NominalPrediction:
    """What the design predicts for a unit reference step with a perfect model and no saturation.

    Attributes
    ----------
    settling_time_s, overshoot, undershoot, static_error : float
        From :func:`step_metrics` on the nominal closed loop ``T = Q Ĝ`` (fractions of the step).
    spec_settling_time_s, band : float
        The spec it is compared with.
    meets_spec : bool
        Settling time within the spec (and the voltage demand within the limits, when checked).
    reason : str or None
        Why the spec is missed, in one sentence.
    time_s, response : ndarray, shape (N,)
        The nominal step response ``T`` at ``t = kT`` (reference steps at ``k = 0``).
    """

    settling_time_s: float
    overshoot: float
    undershoot: float
    static_error: float
    spec_settling_time_s: float
    band: float
    meets_spec: bool
    reason: str | None
    time_s: np.ndarray = field(repr=False)
    response: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        return {"settling_time": _finite_or_none(self.settling_time_s), "overshoot": self.overshoot,
                "undershoot": self.undershoot, "static_error": self.static_error,
                "spec_settling_time": self.spec_settling_time_s, "settling_band": self.band,
                "meets_spec": bool(self.meets_spec), "reason": self.reason}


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


@dataclass(frozen=True)
class IMCDesign:
    """The IMC design of one axis.

    Attributes
    ----------
    axis, design : str
    sample_time_s, settling_time_s, settling_band : float
        The design inputs.
    tau_s : float
        Filter time constant τ of ``F = 1 / (τs + 1)^n``.
    filter_order : int
        ``n``.
    static_gain : float
        ``K`` of eq. 7.
    delay_samples : int
        Delay of the internal model beyond the sensor's ``z^-1``.
    internal_model, imc_controller, filter : DiscreteTF
        ``Ĝ(z)``, ``Q(z)``, ``F(z)``.
    noninvertible, invertible : DiscreteTF
        ``Ĝ₊(z)`` (unit DC gain) and ``Ĝ₋(z)`` with ``Ĝ = Ĝ₊ Ĝ₋``.
    inverted_zeros, allpass_zeros, removed_zeros : ndarray of complex
        Sampled zeros of Ĝ that Q cancels, that go into the all-pass factor, and that
        are replaced by their static gain.
    dynamics : Dynamics
        The continuous D(s) the design started from.
    nominal : NominalPrediction
    robustness : Robustness
    voltage : VoltageDemand or None
    """

    axis: str
    design: str
    sample_time_s: float
    settling_time_s: float
    settling_band: float
    tau_s: float
    filter_order: int
    static_gain: float
    delay_samples: int
    internal_model: DiscreteTF
    imc_controller: DiscreteTF
    filter: DiscreteTF
    noninvertible: DiscreteTF
    invertible: DiscreteTF
    inverted_zeros: np.ndarray = field(repr=False)
    allpass_zeros: np.ndarray = field(repr=False)
    removed_zeros: np.ndarray = field(repr=False)
    dynamics: Dynamics = field(repr=False)
    nominal: NominalPrediction
    robustness: Robustness
    voltage: VoltageDemand | None = None

    @property
    def meets_spec(self) -> bool:
        return self.nominal.meets_spec

    def continuous_forms(self) -> dict:
        """The continuous-time counterparts (for the record; the loop runs the discrete forms).

        ``D(s)``, ``F(s) = 1/(τs+1)^n``, ``D₊(s)`` (all-pass of the right-half-plane zeros),
        ``D₋(s) = D / D₊`` and ``Q(s) = F / (K D₋)`` (full) or ``F / K`` (static), each as
        ``{"num": [...], "den": [...]}`` in descending powers of s.
        """
        d = self.dynamics
        f_den = np.poly(np.full(self.filter_order, -1.0 / self.tau_s)) * self.tau_s ** self.filter_order
        rhp = d.zeros[d.zeros.real > 0]
        ap_num = np.real(np.poly(rhp)) if rhp.size else np.array([1.0])
        ap_den = np.real(np.poly(-rhp.conj())) if rhp.size else np.array([1.0])
        sign = (-1.0) ** rhp.size
        ap_num, ap_den = sign * ap_num, ap_den  # D₊(0) = 1
        lhp_zeros = np.concatenate([d.zeros[d.zeros.real <= 0], -rhp.conj()])
        dm = Dynamics(zeros=lhp_zeros, poles=d.poles)
        if self.design == "full":
            q_num = np.polymul([1.0], dm.den) / (self.static_gain * dm.gain)
            q_den = np.polymul(f_den, np.real(np.poly(dm.zeros)) if dm.zeros.size else [1.0])
        else:
            q_num, q_den = np.array([1.0 / self.static_gain]), f_den
        tf = lambda n, dd: {"num": [float(x) for x in n], "den": [float(x) for x in dd]}  # noqa: E731
        return {"D": tf(d.num, d.den), "F": tf([1.0], f_den), "D_plus": tf(ap_num, ap_den),
                "D_minus": tf(dm.num, dm.den), "Q": tf(q_num, q_den), "K": self.static_gain,
                "note": "continuous-time counterparts for reference; the loop runs imc_controller and internal_model"}

    def to_dict(self) -> dict:
        """The design record written next to the contract keys of the axis in CONTROLLER.json."""
        zl = lambda z: [[float(x.real), float(x.imag)] for x in np.asarray(z)]  # noqa: E731
        d = {
            "design": {"method": self.design, "domain": "discrete", "why": _DOMAIN_NOTE,
                       "settling_time": self.settling_time_s, "settling_band": self.settling_band,
                       "sample_time": self.sample_time_s, "tau": self.tau_s, "filter_order": self.filter_order,
                       "static_gain": self.static_gain, "delay_samples": self.delay_samples,
                       "filter": self.filter.to_dict(), "noninvertible": self.noninvertible.to_dict(),
                       "invertible": self.invertible.to_dict(), "inverted_zeros": zl(self.inverted_zeros),
                       "allpass_zeros": zl(self.allpass_zeros), "removed_zeros": zl(self.removed_zeros)},
            "continuous_time": self.continuous_forms(),
            "nominal": self.nominal.to_dict(),
            "robustness": self.robustness.to_dict(),
        }
        if self.voltage is not None:
            d["voltage_demand"] = self.voltage.to_dict()
        return d

    def summary(self) -> dict:
        """A short summary for the terminal and ``--json``."""
        r = self.robustness
        s = {"design": self.design, "tau_s": self.tau_s, "filter_order": self.filter_order,
             "settling_time_s": _finite_or_none(self.nominal.settling_time_s),
             "overshoot": self.nominal.overshoot, "undershoot": self.nominal.undershoot,
             "static_error": self.nominal.static_error, "meets_spec": bool(self.nominal.meets_spec),
             "reason": self.nominal.reason, "min_tolerated_error": r.min_tolerated,
             "min_tolerated_at_hz": r.min_tolerated_at_rad_s / (2 * math.pi),
             "uncertainty_margin": r.margin,
             "uncertainty_margin_at_hz": None if r.margin_at_rad_s is None else r.margin_at_rad_s / (2 * math.pi)}
        if self.voltage is not None:
            s["peak_voltage_v"] = self.voltage.peak_u_v
            s["max_step_um"] = self.voltage.max_step_um
        return s


# --------------------------------------------------------------------------- design
def format_apart(x: float, ref: float, digits: int = 3) -> tuple[str, str]:
    """``x`` and ``ref`` printed with ``digits`` significant digits, more when they would print the same.

    A message that compares two numbers ("settles in 20 ms, not 20 ms") must show the difference.

    Parameters
    ----------
    x, ref : float
        The number reported and the one it is compared with (same unit).
    digits : int
        Significant digits at least.

    Returns
    -------
    tuple of str
        ``(x, ref)`` formatted, with up to 9 significant digits.
    """
    for d in range(digits, 10):
        a, b = f"{x:.{d}g}", f"{ref:.{d}g}"
        if a != b:
            return a, b
    return a, b


def _poly_from_roots(roots) -> np.ndarray:
    """Coefficients of prod(1 - r z^-1) in powers of z^-1 (real)."""
    roots = np.asarray(roots, dtype=complex)
    return np.real(np.poly(roots)) if roots.size else np.array([1.0])


def internal_model_tf(dynamics: Dynamics, sample_time_s: float, *, static_gain: float = 1.0,
                      delay_samples: int = 0) -> DiscreteTF:
    """``Ĝ(z) = K z^-d D`` sampled with the sensor convention (ZOH, strictly causal), ``Ĝ(1) = K``.

    Parameters
    ----------
    dynamics : Dynamics
        D(s), D(0) = 1.
    sample_time_s : float
        Sample time in s.
    static_gain : float
        K of paper eq. 7 (1 when the compensator is the exact inverse of the hysteresis).
    delay_samples : int
        Extra input delay in samples (the hysteresis model's ``delay_samples``).

    Returns
    -------
    DiscreteTF
        With ``b[0] == 0`` exactly.
    """
    b, a = dynamics.sensor_tf(sample_time_s)
    b = np.concatenate([np.zeros(int(delay_samples)), b])
    b = b * (static_gain * np.sum(a) / np.sum(b))  # D(0) = 1 exactly, not to rounding of the ZOH
    b[: 1 + int(delay_samples)] = 0.0
    return DiscreteTF.normalised(b, a)


def _factor(g: DiscreteTF):
    """Split Ĝ into Ĝ₊ (delay, all-pass of outer zeros, static gain of ringing zeros) and Ĝ₋."""
    b = g.b
    scale = np.max(np.abs(b))
    nz = np.flatnonzero(np.abs(b) > 1e-13 * scale)
    n_delay = int(nz[0])
    c = b[n_delay: int(nz[-1]) + 1]
    zeros = np.roots(c) if c.size > 1 else np.zeros(0, dtype=complex)
    inverted, allpass, removed = [], [], []
    for z in zeros:
        mod = abs(z)
        ringing = z.real < 0 and mod > RINGING_RADIUS
        if mod <= UNIT_CIRCLE_RADIUS and not ringing:
            inverted.append(z)
        elif mod > 1.0 and z.real >= 0 and abs(1.0 / z) <= UNIT_CIRCLE_RADIUS:
            allpass.append(z)
        else:
            removed.append(z)
    inverted, allpass, removed = (np.array(x, dtype=complex) for x in (inverted, allpass, removed))
    reflected = 1.0 / allpass.conj() if allpass.size else np.zeros(0, dtype=complex)
    p_num = _poly_from_roots(np.concatenate([allpass, removed]))
    p_den = _poly_from_roots(reflected)
    p_num = p_num * (np.sum(p_den) / np.sum(p_num))  # Ĝ₊(1) = 1
    plus = DiscreteTF.normalised(np.concatenate([np.zeros(n_delay), p_num]), p_den)
    m_num = _poly_from_roots(np.concatenate([inverted, reflected]))
    k = g.dc_gain()
    m_num = m_num * (k * np.sum(g.a) / np.sum(m_num))  # Ĝ₋(1) = Ĝ(1) = K
    minus = DiscreteTF.normalised(m_num, g.a)
    return plus, minus, inverted, allpass, removed


def filter_order(dynamics: Dynamics, sample_time_s: float) -> int:
    """Order n of the full design's filter F: the relative degree of D(s) seen at the sample rate (at least 1).

    A zero above the Nyquist frequency ``π / T`` changes ``|D(jω)|`` by less than a factor
    ``√2`` anywhere the loop runs, so it does not count: a step fit often places a
    poorly determined zero pair far out (at ten times the Nyquist frequency, say), and
    counting it would lower ``n`` and make ``Q = F / Ĝ₋`` ask for a high-frequency gain
    (voltage, noise) the true plant does not need.  Poles always count, so ``F / D₋(s)``
    stays proper.

    Parameters
    ----------
    dynamics : Dynamics
        D(s), zeros and poles in rad/s.
    sample_time_s : float
        Loop sample time, in s.

    Returns
    -------
    int
        ``max(1, n_poles - n_zeros below the Nyquist frequency)``.
    """
    nyquist = math.pi / float(sample_time_s)
    n_zeros = int(np.count_nonzero(np.abs(dynamics.zeros) < nyquist))
    return max(1, int(dynamics.poles.size) - n_zeros)


def _filter_tf(tau_s: float, order: int, sample_time_s: float) -> DiscreteTF:
    alpha = math.exp(-sample_time_s / tau_s)
    b, a = np.array([1.0]), np.array([1.0])
    for _ in range(order):
        b = np.convolve(b, [1.0 - alpha])
        a = np.convolve(a, [1.0, -alpha])
    return DiscreteTF(b, a)


def _series(*tfs: DiscreteTF) -> DiscreteTF:
    b, a = np.array([1.0]), np.array([1.0])
    for tf in tfs:
        b, a = np.convolve(b, tf.b), np.convolve(a, tf.a)
    return DiscreteTF(b, a)


def _slowest_visible_pole(dynamics: Dynamics) -> complex:
    """The slowest pole of D whose mode carries at least 5 % of the largest mode of the step response.

    A pole a zero nearly cancels (a fit's near pair) barely shows in the response; naming it as what
    keeps the static design slow would mislead.  Falls back to the slowest pole (repeated poles).
    """
    poles = np.asarray(dynamics.poles, dtype=complex)
    zeros = np.asarray(dynamics.zeros, dtype=complex)
    slowest = poles[np.argmin(np.abs(poles))]
    amp = np.empty(poles.size)
    for i, p in enumerate(poles):
        others = np.delete(poles, i)
        if np.any(others == p):
            return slowest
        amp[i] = abs(np.prod(p - zeros) / (np.prod(p - others) * p))   # |residue of D(s)/s| up to the gain
    visible = poles[amp >= 0.05 * amp.max()]
    return visible[np.argmin(np.abs(visible))]


def _slowest_time_constant_s(tfs, sample_time_s: float) -> float:
    slow = 0.0
    for tf in tfs:
        p = tf.poles()
        if p.size:
            r = float(np.max(np.abs(p)))
            if r >= 1.0:
                return math.inf
            if r > 0:
                slow = max(slow, -sample_time_s / math.log(r))
    return slow


def _step_response(tfs, n: int) -> np.ndarray:
    from scipy.signal import lfilter

    y = np.ones(n)
    for tf in tfs:
        y = lfilter(tf.b, tf.a, y)
    return y


def check_spec(settling_time_s: float, sample_time_s: float, settling_band: float = 0.05, name: str = "") -> None:
    """Refuse a settling-time spec, sample time or band that no design can be judged against.

    Raises
    ------
    ModelError
        A non-positive or non-finite value, a band outside (0, 1), a spec shorter than
        ``MIN_SETTLING_SAMPLES`` samples, or one so long that its step response would need
        more than ``MAX_HORIZON_SAMPLES`` samples.
    """
    ts, spec, band = float(sample_time_s), float(settling_time_s), float(settling_band)
    if not (math.isfinite(ts) and ts > 0):
        raise ModelError(f"{name}the sample time must be a positive number of seconds, not {sample_time_s!r}")
    if not (0.0 < band < 1.0):
        raise ModelError(f"{name}the settling band must be between 0 and 1 (a fraction such as 0.05), not {band:g}")
    if not (math.isfinite(spec) and spec > 0):
        raise ModelError(f"{name}the settling time must be a positive number of seconds, not {settling_time_s!r}")
    if spec < MIN_SETTLING_SAMPLES * ts:
        raise ModelError(f"{name}a settling time of {spec * 1e3:.4g} ms is only {spec / ts:.3g} sample periods of "
                         f"{ts * 1e3:.4g} ms; ask for at least {MIN_SETTLING_SAMPLES} sample periods "
                         f"({MIN_SETTLING_SAMPLES * ts * 1e3:.4g} ms)")
    if 5.0 * spec / ts > MAX_HORIZON_SAMPLES:
        raise ModelError(f"{name}a settling time of {spec:g} s is {spec / ts:.3g} sample periods of {ts * 1e3:.4g} ms, "
                         f"too long to design and check at that sample time (at most "
                         f"{MAX_HORIZON_SAMPLES * ts / 5:g} s); use a longer sample time")


def _horizon(settling_time_s: float, sample_time_s: float, tfs) -> int:
    slow = _slowest_time_constant_s(tfs, sample_time_s)
    if not math.isfinite(slow):
        raise ModelError("the designed loop has a pole on or outside the unit circle")
    t = max(5.0 * settling_time_s, 12.0 * slow)
    return int(min(max(64, math.ceil(t / sample_time_s) + 1), MAX_HORIZON_SAMPLES))


def _settling(tfs, settling_time_s: float, sample_time_s: float, band: float) -> tuple[StepMetrics, np.ndarray]:
    n = _horizon(settling_time_s, sample_time_s, tfs)
    y = _step_response(tfs, n)
    final = float(np.prod([tf.dc_gain() for tf in tfs]))
    return step_metrics(y, sample_time_s, band=band, final=final), y


def _solve_tau(plus: DiscreteTF, order: int, settling_time_s: float, sample_time_s: float, band: float) -> float:
    """The largest τ whose nominal loop F_τ Ĝ₊ settles within the spec (None when none does)."""
    def settles(tau: float) -> bool:
        m, _ = _settling([_filter_tf(tau, order, sample_time_s), plus], settling_time_s, sample_time_s, band)
        return m.settling_time_s <= settling_time_s * (1.0 - 1e-9)  # rounding margin for the final Q Ĝ

    lo_tau = sample_time_s / 50.0
    if not settles(lo_tau):
        return None
    grid = np.geomspace(lo_tau, settling_time_s, 48)
    ok = np.array([settles(t) for t in grid])
    last = int(np.flatnonzero(ok)[-1])
    if last == grid.size - 1:
        return float(grid[-1])
    lo, hi = float(grid[last]), float(grid[last + 1])
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if settles(mid):
            lo = mid
        else:
            hi = mid
        if hi / lo - 1.0 < 1e-10:
            break
    return lo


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
        return Dynamics(zeros=z, poles=p)
    except ModelError:
        return None


def _uncertainty(dynamics: Dynamics, omega: np.ndarray, sample_time_s: float) -> np.ndarray | None:
    """1-σ multiplicative model error on ``omega``: from the roots' joint covariance when the model has it,
    else from each root's standard deviation on its own (root-sum-square)."""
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


def _robustness(q: DiscreteTF, g: DiscreteTF, dynamics: Dynamics, sample_time_s: float) -> Robustness:
    nyq = math.pi / sample_time_s
    omega = np.geomspace(nyq * 1e-5, nyq, 300)
    t = np.abs(q.freqresp(omega, sample_time_s) * g.freqresp(omega, sample_time_s))
    tol = 1.0 / np.maximum(t, 1e-300)
    k = int(np.argmin(tol))
    unc = _uncertainty(dynamics, omega, sample_time_s)
    margin = at = None
    if unc is not None and np.any(unc > 0):
        ratio = np.where(unc > 0, tol / np.where(unc > 0, unc, 1.0), np.inf)
        j = int(np.argmin(ratio))
        margin, at = float(ratio[j]), float(omega[j])
    return Robustness(omega_rad_s=omega, tolerated=tol, min_tolerated=float(tol[k]),
                      min_tolerated_at_rad_s=float(omega[k]), uncertainty=unc, margin=margin, margin_at_rad_s=at)


def design_imc(dynamics: Dynamics, settling_time_s: float, sample_time_s: float, *, design: str = "full",
               settling_band: float = 0.05, static_gain: float = 1.0, delay_samples: int = 0,
               axis: str = "") -> IMCDesign:
    """Design the IMC filter Q and internal model Ĝ of one axis from a settling-time spec.

    Parameters
    ----------
    dynamics : Dynamics
        D(s) of the axis, D(0) = 1 (zeros and poles in rad/s).
    settling_time_s : float
        Closed-loop settling time wanted, in s (in the band ``settling_band``).
    sample_time_s : float
        Loop sample time, in s.
    design : {'full', 'static'}
        ``'full'``: Q = F / Ĝ₋ (Ĝ₊ = delay, all-pass and ringing zeros not inverted);
        ``'static'``: the paper's Q = F / K (eq. 10).
    settling_band : float
        Settling band as a fraction of the step (0.05: the paper's 20 ms ≈ 3τ).
    static_gain : float
        K of eq. 7.
    delay_samples : int
        Input delay of the axis in samples (the hysteresis delay).
    axis : str
        Name, for messages.

    Returns
    -------
    IMCDesign
        With the nominal prediction and the robustness figure (no voltage check:
        see :func:`voltage_demand`).

    Raises
    ------
    ModelError
        Unknown design, a settling time shorter than ``MIN_SETTLING_SAMPLES`` samples,
        or one the non-invertible part (delay, non-minimum-phase zeros) alone cannot meet.

    References
    ----------
    Paper section IV-C, fig. 8, eq. 9-10; Morari and Zafiriou, Robust Process Control (1989), ch. 3 and 7.
    """
    if design not in DESIGNS:
        raise ModelError(f"unknown IMC design {design!r}; use 'full' or 'static'")
    ts, spec, band = float(sample_time_s), float(settling_time_s), float(settling_band)
    name = f"axis {axis}: " if axis else ""
    check_spec(spec, ts, band, name)
    if not (math.isfinite(static_gain) and static_gain != 0):
        raise ModelError(f"{name}the static gain K must be a non-zero number, not {static_gain!r}")
    g = internal_model_tf(dynamics, ts, static_gain=static_gain, delay_samples=delay_samples)
    plus, minus, inverted, allpass, removed = _factor(g)

    if design == "full":
        order = filter_order(dynamics, ts)
        tau = _solve_tau(plus, order, spec, ts, band)
        if tau is None:
            m, _ = _settling([_filter_tf(ts / 50.0, order, ts), plus], spec, ts, band)
            raise ModelError(f"{name}a settling time of {spec * 1e3:.4g} ms cannot be reached: the part of the model "
                             f"that cannot be inverted (the sensor's one-sample delay, {delay_samples} more samples "
                             f"of delay and {allpass.size + removed.size} non-invertible zeros) alone settles in "
                             f"{m.settling_time_s * 1e3:.4g} ms")
        filt = _filter_tf(tau, order, ts)
        q = _series(filt, DiscreteTF(minus.a, [1.0]))
        q = DiscreteTF.normalised(q.b, np.convolve(q.a, minus.b))
    else:
        order = 1
        tau = spec / math.log(1.0 / band)
        filt = _filter_tf(tau, order, ts)
        q = DiscreteTF(filt.b / static_gain, filt.a)
    # no static error: Q(1) Ĝ(1) = 1 to rounding
    q = DiscreteTF(q.b / (q.dc_gain() * g.dc_gain()), q.a)

    metrics, y = _settling([q, g], spec, ts, band)
    meets = metrics.settling_time_s <= spec * (1.0 + 1e-9)
    reason = None
    if not meets:
        got_ms, spec_ms = format_apart(metrics.settling_time_s * 1e3, spec * 1e3)
        if design == "static":
            slow = _slowest_visible_pole(dynamics)
            reason = (f"the static design Q = F/K (paper eq. 10) leaves the poles of D in the loop (the slowest at "
                      f"{slow.real:.4g} rad/s, time constant {-1e3 / slow.real:.3g} ms), so the nominal loop settles "
                      f"in {got_ms} ms, not {spec_ms} ms; use the full design")
        else:
            reason = f"the nominal loop settles in {got_ms} ms, not {spec_ms} ms"
    nominal = NominalPrediction(settling_time_s=metrics.settling_time_s, overshoot=metrics.overshoot,
                                undershoot=metrics.undershoot, static_error=abs(1.0 - q.dc_gain() * g.dc_gain()),
                                spec_settling_time_s=spec, band=band, meets_spec=bool(meets), reason=reason,
                                time_s=np.arange(y.size) * ts, response=y)
    robust = _robustness(q, g, dynamics, ts)
    return IMCDesign(axis=axis, design=design, sample_time_s=ts, settling_time_s=spec, settling_band=band,
                     tau_s=float(tau), filter_order=int(order), static_gain=float(static_gain),
                     delay_samples=int(delay_samples), internal_model=g, imc_controller=q, filter=filt,
                     noninvertible=plus, invertible=minus, inverted_zeros=inverted, allpass_zeros=allpass,
                     removed_zeros=removed, dynamics=dynamics, nominal=nominal, robustness=robust)


# --------------------------------------------------------------------------- voltage demand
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
    0 V on the paper's ±10 V amplifiers).  The six-line loop (contract section 3) starts its filters at zero, i.e.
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


# --------------------------------------------------------------------------- whole controller
@dataclass(frozen=True)
class SynthesisResult:
    """The result of :func:`synthesize_controller`.

    Attributes
    ----------
    controller : Controller
        Ready for :func:`piezo_ident.control.controller.save_controller`.
    designs : dict
        ``{axis: IMCDesign}``.
    """

    controller: Controller
    designs: dict

    @property
    def meets_spec(self) -> bool:
        """True when every axis's nominal prediction meets the spec."""
        return all(d.nominal.meets_spec for d in self.designs.values())

    def summary(self) -> dict:
        """Per-axis summary plus the overall verdict (for the CLI and ``--json``)."""
        return {"sample_time_s": self.controller.sample_time_s, "meets_spec": self.meets_spec,
                "axes": {ax: d.summary() for ax, d in self.designs.items()}}


def synthesize_controller(model: dict, settling_time_s: float, *, sample_time_s: float | None = None,
                          design: str = "full", settling_band: float = 0.05, axes=("y", "z")) -> SynthesisResult:
    """The controller of contract section 3 from a MODEL.json document and a settling-time spec.

    Per axis: compensator = the analytic inverse of the hysteresis (eq. 4-5),
    voltage limits from ``axes.<ax>.voltage_limits`` (±10 V when absent),
    and the IMC design of :func:`design_imc` on ``axes.<ax>.dynamics`` with
    ``K = axes.<ax>.compensated_gain`` (1 when absent: the compensator is the
    exact inverse).  The voltage a full-range step asks for is checked
    against the limits.

    Parameters
    ----------
    model : dict
        A MODEL.json document (checked with :func:`piezo_ident.io.modelfile.check_model`).
    settling_time_s : float
        Closed-loop settling time wanted, in s.
    sample_time_s : float, optional
        Loop sample time; defaults to the model's (``axes.<ax>.dynamics.sample_time``,
        else ``hysteresis.sample_time``, else ``sensor.sample_time``).
    design : {'full', 'static'}
    settling_band : float
        Fraction of the step (default 0.05).
    axes : sequence of str
        Axes to design.

    Returns
    -------
    SynthesisResult

    Raises
    ------
    ModelError
        A missing or unusable section, a hysteresis that cannot be inverted, no sample time
        anywhere, axes fitted at different sample times with none given, a spec the design
        cannot reach, or a spec so fast that even a tenth of the full-range step saturates.

    Warns
    -----
    PiezoIdentWarning
        The sample time differs from the model's; a hysteresis delay that is not a whole number
        of the new samples; a full-range step that saturates the voltage; a fit uncertainty larger
        than the tolerated model error; a missed spec (static).
    """
    model = check_model(model)
    if not axes:
        raise ModelError("give at least one axis to design")
    ax_ts = {}
    for ax in axes:
        sec = model["axes"].get(ax)
        if not isinstance(sec, dict):
            raise ModelError(f"the model has no axis {ax}; run fit-hysteresis and fit-dynamics for it first")
        get_section(model, ax, "hysteresis")
        get_section(model, ax, "dynamics")
        ax_ts[ax] = axis_sample_time(sec, ax)
    if sample_time_s is None:
        ts = model_sample_time(model, axes)
        if ts is None:
            raise ModelError("the model does not state its sample time; give one with --sample-time")
    else:
        ts = float(sample_time_s)
        if not (math.isfinite(ts) and ts > 0):
            raise ModelError(f"the sample time must be positive, not {sample_time_s!r}")

    designs, axis_ctrl = {}, {}
    for ax in axes:
        sec = model["axes"][ax]
        try:
            hyst = PIModel.from_dict(sec["hysteresis"])
            dyn = Dynamics.from_dict(sec["dynamics"])
        except ModelError as exc:
            raise ModelError(f"axis {ax} of the model: {exc}") from None
        why = hyst.invertibility_problem()
        if why is not None:
            raise ModelError(f"axis {ax}: the hysteresis model cannot be inverted into a compensator: {why}")
        # the compensator starts as if the actuator rests at its operating voltage (0 V on a bipolar
        # amplifier), not in the state the fitted recording began in
        limits = voltage_limits(sec, ax)
        u_op = operating_voltage(limits)
        hyst = tared(hyst.at_rest(u_op), u_op)
        comp = hyst.inverse()
        try:
            k = float(sec.get("compensated_gain", 1.0))
        except (TypeError, ValueError):
            raise ModelError(f"axis {ax}: compensated_gain must be a number, not "
                             f"{sec.get('compensated_gain')!r}") from None
        # the delay counts samples of the hysteresis recording, whatever the rate of the steps or the loop
        hyst_ts = section_sample_time(sec["hysteresis"], f"axes.{ax}.hysteresis") or ax_ts[ax] or ts
        delay, exact = delay_in_samples(hysteresis_delay_s(sec["hysteresis"], hyst_ts), ts)
        if abs(exact - delay) > 1e-6:
            warnings.warn(f"axis {ax}: the hysteresis delay of {hyst.delay_samples} samples at {hyst_ts:g} s "
                          f"is {exact:.3g} samples at {ts:g} s; the design uses {delay}", PiezoIdentWarning,
                          stacklevel=2)
        model_ts = ax_ts[ax]
        if model_ts is not None and abs(model_ts / ts - 1.0) > 1e-9:
            warnings.warn(f"axis {ax}: the model was fitted at a sample time of {model_ts:g} s and the controller "
                          f"runs at {ts:g} s; D(s) is resampled (fine for a continuous-time model, but its "
                          f"accuracy was only checked at {model_ts:g} s)", PiezoIdentWarning, stacklevel=2)
        d = design_imc(dyn, settling_time_s, ts, design=design, settling_band=settling_band, static_gain=k,
                       delay_samples=delay, axis=ax)
        n = d.nominal.response.size
        vd = voltage_demand(d.imc_controller, hyst, comp, limits, n)
        share = vd.max_step_um / vd.step_um if vd.step_um else 0.0
        if not vd.within_limits and share < 1.0 - NEGLIGIBLE_STEP_LOSS:
            asks = (f"{format_apart(vd.peak_u_v, limits[1])[0]} V" if vd.peak_u_v > limits[1] else "") + \
                (" and " if vd.peak_u_v > limits[1] and vd.trough_u_v < limits[0] else "") + \
                (f"{format_apart(vd.trough_u_v, limits[0])[0]} V" if vd.trough_u_v < limits[0] else "")
            max_um, step_txt = format_apart(vd.max_step_um, vd.step_um)
            pct = format_apart(100 * share, 100.0, digits=2)[0] if share > 0.995 else f"{100 * share:.0f}"
            sentence = (f"axis {ax}: a full-range step of {step_txt} µm asks for {asks} "
                        f"through Q and the compensator, beyond the "
                        f"[{limits[0]:g}, {limits[1]:g}] V limits; only steps up to {max_um} µm "
                        f"({pct} % of the range) reach the spec")
            if share < MIN_FEASIBLE_STEP_SHARE:
                raise ModelError(f"a settling time of {settling_time_s * 1e3:.4g} ms is faster than the loop can "
                                 f"reach within the voltage limits ({sentence}); ask for a slower settling time")
            warnings.warn(sentence + "; larger steps saturate and settle more slowly", PiezoIdentWarning,
                          stacklevel=2)
        d = _with_voltage(d, vd)
        r = d.robustness
        if r.margin is not None and r.margin < 1.0:
            warnings.warn(f"axis {ax}: the fit's 1-sigma model uncertainty exceeds what the loop tolerates "
                          f"(1/|T| is {r.margin:.2g} times the uncertainty at {r.margin_at_rad_s / (2 * math.pi):.3g} "
                          f"Hz); robust stability is not guaranteed, ask for a slower settling time",
                          PiezoIdentWarning, stacklevel=2)
        if not d.nominal.meets_spec:
            warnings.warn(f"axis {ax}: {d.nominal.reason}", PiezoIdentWarning, stacklevel=2)
        designs[ax] = d
        axis_ctrl[ax] = AxisController(compensator=comp, voltage_limits_v=limits, imc_controller=d.imc_controller,
                                       internal_model=d.internal_model, extra=d.to_dict())
    extra = {"design": {"method": design, "domain": "discrete", "why": _DOMAIN_NOTE,
                        "settling_time": float(settling_time_s), "settling_band": float(settling_band),
                        "sample_time": ts, "model_sample_time": {a: t for a, t in ax_ts.items()},
                        "meets_spec": all(d.nominal.meets_spec for d in designs.values())}}
    controller = Controller(sample_time_s=ts, axes=axis_ctrl, extra=extra)
    return SynthesisResult(controller=controller, designs=designs)


def _with_voltage(d: IMCDesign, vd: VoltageDemand) -> IMCDesign:
    from dataclasses import replace

    return replace(d, voltage=vd)
