"""The IMC design of one axis (paper section IV-C, fig. 8, eq. 9-10): :func:`design_imc` and :class:`IMCDesign`.

``design='full'`` (default)
    ``cancel`` where that is robust: on a plant without complex poles exactly ``cancel``; a lightly
    damped mode is cancelled only when the loop still meets the spec with the mode moved over its
    uncertainty, else kept in Ĝ₊ with F notched or slowed at it
    (:mod:`piezo_ident.control.imc.resonant`, which says how it decides).
``design='cancel'``
    ``Ĝ = Ĝ₊ Ĝ₋`` (:func:`piezo_ident.control.imc.factor.factorise`) and ``Q = F / Ĝ₋``: the
    nominal closed loop is ``T = Q Ĝ = F Ĝ₊``, every pole of D cancelled.  The order ``n`` of F is the
    relative degree of ``D₋(s)`` (:func:`piezo_ident.control.imc.factor.filter_order`), so that the
    continuous counterpart ``F / D₋`` is proper; τ is the largest that meets the spec
    (:func:`piezo_ident.control.imc.filter.solve_tau`).
``design='static'``
    The paper's choice (eq. 10): ``Q = F / K`` with a first-order F and ``τ = t_s / ln(1 / band)``;
    the poles of D stay in the loop.

Either way the numerator of ``Q`` is scaled so that ``Q(1) Ĝ(1) = 1`` to rounding: no static error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from piezo_ident.control.discrete import DiscreteTF, series
from piezo_ident.control.imc.factor import (Factorisation, factorise, filter_order, fractional_delay_zeros,
                                            internal_model_tf)
from piezo_ident.control.imc.filter import check_spec, continuous_filter, filter_tf, nominal_settling, solve_tau
from piezo_ident.control.imc.resonant import ResonanceReport, checked_report, robust_full_design
from piezo_ident.control.imc.robustness import Robustness, robustness_figure
from piezo_ident.control.imc.voltage import VoltageDemand
from piezo_ident.control.settling import finite_or_none
from piezo_ident.errors import ModelError
from piezo_ident.models.dynamics import Dynamics

DOMAIN_NOTE = ("designed in discrete time on the sampled internal model (ZOH, sensor read before the new "
               "input), so the nominal closed loop is exactly F(z) Ĝ₊(z) at the samples the target runs")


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
        return {"settling_time": finite_or_none(self.settling_time_s), "overshoot": self.overshoot,
                "undershoot": self.undershoot, "static_error": self.static_error,
                "spec_settling_time": self.spec_settling_time_s, "settling_band": self.band,
                "meets_spec": bool(self.meets_spec), "reason": self.reason}



@dataclass(frozen=True)
class IMCDesign:
    """The IMC design of one axis.

    Attributes
    ----------
    axis, design : str
    sample_time_s, settling_time_s, settling_band : float
        The design inputs.
    tau_s : float
        Filter time constant τ of ``F(s) = 1 / (τs + 1)^n`` (:attr:`filter` is its step-invariant image).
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
    resonance : ResonanceReport or None
        The modes of D(s) (complex pole pairs), what the design did with each, and the loop checked
        with each mode moved over its uncertainty; None when D(s) has no complex poles.
    kept_poles : ndarray of complex
        Poles of D(s) the design leaves in the loop (in Ĝ₊): the modes it does not cancel (all, for static).
    notches_rad_s : ndarray
        Frequencies of the notch zeros of F (on the unit circle), in rad/s.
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
    resonance: ResonanceReport | None = field(default=None, repr=False)
    kept_poles: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=complex), repr=False)
    notches_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    @property
    def robust(self) -> bool:
        """True unless the loop misses the spec with a mode moved over its uncertainty (:attr:`resonance`)."""
        return self.resonance is None or self.resonance.robust

    @property
    def meets_spec(self) -> bool:
        """The nominal loop meets the spec, and so does every loop with a mode moved over its uncertainty."""
        return self.nominal.meets_spec and self.robust

    @property
    def reason(self) -> str | None:
        """Why the spec is missed (nominally, or robustly), None when it is met."""
        if not self.nominal.meets_spec:
            return self.nominal.reason
        return None if self.robust else self.resonance.reason

    def continuous_forms(self) -> dict:
        """The continuous-time counterparts (for the record; the loop runs the discrete forms).

        ``D(s)``, ``F(s) = N(s)/(τs+1)^n`` (``N(s) = Π (s² + ω²)/ω²`` over F's notches, 1 without),
        ``D₊(s)`` (all-pass of the right-half-plane zeros, times the modes left in the loop at unit DC
        gain), ``D₋(s) = D / D₊`` and ``Q(s) = F / (K D₋)`` (full, cancel) or ``F / K`` (static), each as
        ``{"num": [...], "den": [...]}`` in descending powers of s; ``delay_s`` the input delay of the
        plant ``K D(s) e^(-s delay_s)`` (not inverted: it is part of Ĝ₊).

        Two of them are exact images of what runs: ``internal_model`` is ``K D(s)`` sampled with the
        sensor convention, and :attr:`filter` is the ZOH image of ``F(s)`` advanced by one sample
        (:func:`piezo_ident.control.imc.filter.filter_tf`).  ``D₊``, ``D₋`` and ``Q(s)`` are the
        continuous design's factors; the discrete ``Ĝ₊``, ``Ĝ₋`` and ``Q(z)`` also handle the
        sampling zeros, which have no continuous counterpart.
        """
        d = self.dynamics
        _, f_den = continuous_filter(self.tau_s, self.filter_order)
        rhp = d.zeros[d.zeros.real > 0]
        ap_num = np.real(np.poly(rhp)) if rhp.size else np.array([1.0])
        ap_den = np.real(np.poly(-rhp.conj())) if rhp.size else np.array([1.0])
        sign = (-1.0) ** rhp.size
        ap_num, ap_den = sign * ap_num, ap_den  # D₊(0) = 1
        lhp_zeros = np.concatenate([d.zeros[d.zeros.real <= 0], -rhp.conj()])
        f_num = np.array([1.0])
        for w in self.notches_rad_s:                      # F's notch: (s² + ω²) / ω² each
            f_num = np.polymul(f_num, [1.0 / w ** 2, 0.0, 1.0])
        kept = np.asarray(self.kept_poles, dtype=complex) if self.design != "static" else np.zeros(0, complex)
        if kept.size:                                     # the modes left in the loop go to D₊ at unit DC
            k_den = np.real(np.poly(kept))
            ap_num, ap_den = ap_num * k_den[-1], np.polymul(ap_den, k_den)
        rest = np.array([x for x in d.poles if not np.any(np.abs(kept - x) < 1e-9 * max(abs(x), 1.0))],
                        dtype=complex)
        dm = Dynamics(zeros=lhp_zeros, poles=rest)
        if self.design != "static":
            q_num = np.polymul(f_num, dm.den) / (self.static_gain * dm.gain)
            q_den = np.polymul(f_den, np.real(np.poly(dm.zeros)) if dm.zeros.size else [1.0])
        else:
            q_num, q_den = np.array([1.0 / self.static_gain]), f_den
        tf = lambda n, dd: {"num": [float(x) for x in n], "den": [float(x) for x in dd]}  # noqa: E731
        return {"D": tf(d.num, d.den), "F": tf(f_num, f_den), "D_plus": tf(ap_num, ap_den),
                "D_minus": tf(dm.num, dm.den), "Q": tf(q_num, q_den), "K": self.static_gain,
                "delay_s": float(d.delay_s),
                "note": "continuous-time counterparts for reference; the loop runs imc_controller and internal_model"}

    def to_tf(self) -> dict:
        """The design's transfer functions as python-control objects.

        Returns
        -------
        dict
            Discrete (``dt`` = :attr:`sample_time_s`): ``"imc_controller"`` Q(z), ``"internal_model"`` Ĝ(z),
            ``"filter"`` F(z), ``"noninvertible"`` Ĝ₊(z), ``"invertible"`` Ĝ₋(z); continuous:
            ``"dynamics"`` D(s) (:meth:`piezo_ident.models.dynamics.Dynamics.to_tf`).
        """
        ts = self.sample_time_s
        tfs = {key: getattr(self, key).to_tf(ts)
               for key in ("imc_controller", "internal_model", "filter", "noninvertible", "invertible")}
        tfs["dynamics"] = self.dynamics.to_tf()
        return tfs

    def to_dict(self) -> dict:
        """The design record written next to the keys of docs/realtime-loop.md of the axis in CONTROLLER.json."""
        zl = lambda z: [[float(x.real), float(x.imag)] for x in np.asarray(z)]  # noqa: E731
        d = {
            "design": {"method": self.design, "domain": "discrete", "why": DOMAIN_NOTE,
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
        if self.resonance is not None:
            d["resonance"] = self.resonance.to_dict()
        return d

    def summary(self) -> dict:
        """A short summary for the terminal and ``--json``."""
        r = self.robustness
        s = {"design": self.design, "tau_s": self.tau_s, "filter_order": self.filter_order,
             "settling_time_s": finite_or_none(self.nominal.settling_time_s),
             "overshoot": self.nominal.overshoot, "undershoot": self.nominal.undershoot,
             "static_error": self.nominal.static_error, "meets_spec": bool(self.meets_spec),
             "reason": self.reason, "min_tolerated_error": r.min_tolerated,
             "min_tolerated_at_hz": r.min_tolerated_at_rad_s / (2 * math.pi),
             "uncertainty_margin": r.margin,
             "uncertainty_margin_at_hz": None if r.margin_at_rad_s is None else r.margin_at_rad_s / (2 * math.pi)}
        if self.voltage is not None:
            s["peak_voltage_v"] = self.voltage.peak_u_v
            s["max_step_um"] = self.voltage.max_step_um
        if self.resonance is not None:
            s["resonance"] = self.resonance.summary()
            s["robust"] = bool(self.robust)
        return s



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



@dataclass(frozen=True)
class _Problem:
    """What every design of Q starts from: the axis, its sampled model and the spec."""

    dynamics: Dynamics
    fac: Factorisation
    spec: float
    ts: float
    band: float
    static_gain: float
    delay_samples: int
    name: str
    g: DiscreteTF


@dataclass(frozen=True)
class _Designed:
    """What a designer of Q returns: τ, F's order, F, Q before its DC scaling, the factors, the modes' report."""

    tau: float
    order: int
    filt: DiscreteTF
    q: DiscreteTF
    plus: DiscreteTF
    minus: DiscreteTF
    resonance: ResonanceReport | None = None
    kept_poles: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=complex))
    notches_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _unreachable(p: _Problem, order: int) -> ModelError:
    m, _ = nominal_settling([filter_tf(p.ts / 50.0, order, p.ts), p.fac.plus], p.spec, p.ts, p.band)
    n_zeros = p.fac.allpass_zeros.size + p.fac.removed_zeros.size
    return ModelError(f"{p.name}a settling time of {p.spec * 1e3:.4g} ms cannot be reached: the part of the model "
                      f"that cannot be inverted (the sensor's one-sample delay, "
                      f"{p.delay_samples + p.dynamics.delay_s / p.ts:.3g} more samples "
                      f"of delay and {n_zeros} non-invertible zero{'' if n_zeros == 1 else 's'}) alone settles in "
                      f"{m.settling_time_s * 1e3:.4g} ms")


def _cancel_design(p: _Problem) -> _Designed:
    """``Q = F / Ĝ₋`` with the largest τ whose ``F Ĝ₊`` meets the spec, every pole of D cancelled."""
    order = filter_order(p.dynamics, p.ts)
    tau = solve_tau(p.fac.plus, order, p.spec, p.ts, p.band)
    if tau is None:
        raise _unreachable(p, order)
    filt = filter_tf(tau, order, p.ts)
    minus = p.fac.minus
    q = series(filt, DiscreteTF(minus.a, [1.0]))
    q = DiscreteTF.normalised(q.b, np.convolve(q.a, minus.b))
    return _Designed(tau, order, filt, q, p.fac.plus, minus, checked_report(p, q, "cancel"))


def _full_design(p: _Problem) -> _Designed:
    """``cancel`` where cancelling each mode is robust, else the mode kept in Ĝ₊ and F shaped against it."""
    tau, cand, report = robust_full_design(p, p.g)
    if tau is None:
        raise _unreachable(p, filter_order(p.dynamics, p.ts))
    s = cand.structure
    filt, q = s.unscaled_q(tau, p.ts)
    return _Designed(tau, s.order, filt, q, s.plus, s.minus, report, s.kept, s.notches_rad_s)


def _static_design(p: _Problem) -> _Designed:
    """The paper's ``Q = F / K`` (eq. 10), first order, ``τ = t_s / ln(1 / band)``: ``(τ, 1, F, Q)``."""
    tau = p.spec / math.log(1.0 / p.band)
    filt = filter_tf(tau, 1, p.ts)
    q = DiscreteTF(filt.b / p.static_gain, filt.a)
    return _Designed(tau, 1, filt, q, p.fac.plus, p.fac.minus, checked_report(p, q, "keep"), p.dynamics.poles)


#: the designs of Q by name
_DESIGNERS = {"full": _full_design, "cancel": _cancel_design, "static": _static_design}
DESIGNS = tuple(_DESIGNERS)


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
    design : {'full', 'cancel', 'static'}
        ``'cancel'``: Q = F / Ĝ₋ (Ĝ₊ = delay, all-pass and ringing zeros not inverted), every pole cancelled;
        ``'full'``: ``'cancel'`` where cancelling each lightly damped mode is robust, the mode kept in
        Ĝ₊ with F notched or slowed at it where not (:mod:`piezo_ident.control.imc.resonant`);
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
        see :func:`piezo_ident.control.imc.voltage.voltage_demand`).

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
        raise ModelError(f"unknown IMC design {design!r}; use " + " or ".join(repr(d) for d in DESIGNS))
    ts, spec, band = float(sample_time_s), float(settling_time_s), float(settling_band)
    name = f"axis {axis}: " if axis else ""
    check_spec(spec, ts, band, name)
    if not (math.isfinite(static_gain) and static_gain != 0):
        raise ModelError(f"{name}the static gain K must be a non-zero number, not {static_gain!r}")
    g = internal_model_tf(dynamics, ts, static_gain=static_gain, delay_samples=delay_samples)
    fac = factorise(g, fractional_delay_zeros(dynamics, ts))    # the input delay of D belongs to Ĝ₊
    inverted, allpass, removed = fac.inverted_zeros, fac.allpass_zeros, fac.removed_zeros
    res = _DESIGNERS[design](_Problem(dynamics, fac, spec, ts, band, static_gain, int(delay_samples), name, g))
    tau, order, filt, q, plus, minus = res.tau, res.order, res.filt, res.q, res.plus, res.minus
    # no static error: Q(1) Ĝ(1) = 1 to rounding
    q = DiscreteTF(q.b / (q.dc_gain() * g.dc_gain()), q.a)

    metrics, y = nominal_settling([q, g], spec, ts, band)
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
    robust = robustness_figure(q, g, dynamics, ts)
    return IMCDesign(axis=axis, design=design, sample_time_s=ts, settling_time_s=spec, settling_band=band,
                     tau_s=float(tau), filter_order=int(order), static_gain=float(static_gain),
                     delay_samples=int(delay_samples), internal_model=g, imc_controller=q, filter=filt,
                     noninvertible=plus, invertible=minus, inverted_zeros=inverted, allpass_zeros=allpass,
                     removed_zeros=removed, dynamics=dynamics, nominal=nominal, robustness=robust,
                     resonance=res.resonance, kept_poles=res.kept_poles, notches_rad_s=res.notches_rad_s)

