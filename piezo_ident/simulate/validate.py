"""Closed-loop validation of a controller on the coupled nonlinear plant of a model file.

:func:`validate_controller` builds the coupled plant of MODEL.json, any number of axes (direct
hysteresis and dynamics of each axis, the coupling paths where the model has
them, the creep of each axis whose section has one (:mod:`piezo_ident.simulate.creep`), the sensor noise
and quantisation, the voltage limits), runs the paper's
experiments (:mod:`piezo_ident.simulate.experiments`) through the compiled loop
(:mod:`piezo_ident.simulate.loop`), measures them (:mod:`piezo_ident.simulate.metrics`) and
checks them against the settling-time spec.

Pass criteria, for a spec ``T_s`` in a band ``b`` and a tolerance ``tol``:

- every reference step (the single-axis steps and every step of the
  series) settles within ``(1 + tol) T_s`` in the ``±b`` band (plus half a
  sample: settling times are whole samples); in the series all axes step
  at the same instants, so the coupling adds to each transient;
- every output disturbance step is rejected within ``(1 + tol) T_s``
  (IMC: the disturbance response is ``1 - T``, the same dynamics as the tracking);
- the static error of every step is within ``tol · b · |step|`` (a tenth of the
  settling band: the loop has integral action, so a larger residual means a
  saturated or mis-matched loop), or within one sensor-noise standard deviation
  when that is larger (the residual of the noise the loop feeds back).

Coupling is reported, not judged (the paper treats it as a disturbance): of every axis into every
other (:attr:`AxisSummary.coupling`), beside the nominal coupling synth-imc predicted for the
controller on the identified model (``coupling.nominal_peak`` of CONTROLLER.json; with cross terms,
the N×N IMC, it cancels the coupling paths).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from piezo_ident.errors import InputError, ModelError
from piezo_ident.simulate.metrics import StepMetrics, step_metrics
from piezo_ident.io.limits import check_model_limits, warn_controller_limits
from piezo_ident.io.modelfile import model_sample_time, next_fit, operating_voltage
from piezo_ident.simulate.experiments import Experiment, paper_experiments

DEFAULT_BAND = 0.05


@dataclass(frozen=True)
class AxisSummary:
    """The headline numbers of one axis (the table of the CLI).

    ``settling_time_s`` is the axis's single step (paper fig. 9); ``worst_settling_time_s`` the
    slowest of all its reference steps and disturbance rejections; the coupling is what this
    axis's single step does to the *other* axes, relative to this step, as the paper reports it
    (the y_r step moves z by at most 0.3/23, fig. 9-c; the z_r step moves y by about 0.5/11, fig. 9-b):
    the scalar fields that of the axis moved most, ``coupling`` ``{other axis: {'peak_um', 'static_um',
    'peak_ratio'}}`` of each.  ``nominal_coupling_peak_ratio`` is what synth-imc predicted for it (None
    when the controller does not say).
    """

    axis: str
    step_um: float
    settling_time_s: float
    worst_settling_time_s: float
    static_error_um: float
    worst_static_error_um: float
    overshoot_pct: float
    undershoot_pct: float
    coupling_peak_um: float
    coupling_peak_ratio: float
    static_coupling_um: float
    disturbance_settling_time_s: float
    nominal_coupling_peak_ratio: float | None = None
    coupling: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class ValidationResult:
    """The outcome of :func:`validate_controller`.

    Attributes
    ----------
    passed : bool
        True when every criterion holds (see the module docstring).
    reasons : tuple of str
        One sentence per missed criterion (empty when passed).
    settling_time_s, settling_band, tolerance : float
        The spec it was judged against.
    axes : dict
        ``{axis: AxisSummary}``, every axis of the controller.
    metrics : dict
        ``{experiment name: [StepMetrics, ...]}``, one per step applied.
    experiments : dict
        ``{experiment name: Experiment}`` (the closed-loop runs, for the figures).
    plant : Cantilever
        The plant simulated.
    creep_axes : tuple of str
        The axes whose creep (the model's ``creep`` section) the plant simulated.
    design : str or None
        The design choice the controller states (``'full'``, ``'static'``), None when it states none.
    decoupled : bool
        True when the controller has cross terms (docs/realtime-loop.md, version 2).
    coupling_record : dict or None
        The ``coupling`` record synth-imc wrote into the controller (predicted peaks with and without cross
        terms, the cross paths, the 2x2 margins), when there is one.
    tracking, tracking_without_compensator : dict
        ``{experiment name: [TrackingMetrics, ...]}`` of the user's reference and scans
        (:mod:`piezo_ident.simulate.tracking`); the scans also with each compensator a straight line.
    tracking_prefiltered : dict
        The scans with the loop given the scan prefiltered by the inverse of its nominal reference response
        (:func:`piezo_ident.control.prefilter.periodic_prefilter`: no lag in periodic steady state).
    """

    passed: bool
    reasons: tuple
    settling_time_s: float
    settling_band: float
    tolerance: float
    axes: dict
    metrics: dict
    experiments: dict = field(repr=False)
    plant: object = field(repr=False)
    creep_axes: tuple = ()
    design: str | None = None
    decoupled: bool = False
    coupling_record: dict | None = field(default=None, repr=False)
    tracking: dict = field(default_factory=dict)
    tracking_without_compensator: dict = field(default_factory=dict)
    tracking_prefiltered: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """A JSON-ready summary (no time series)."""
        return {
            "passed": self.passed,
            "reasons": list(self.reasons),
            "settling_time_s": self.settling_time_s,
            "settling_band": self.settling_band,
            "tolerance": self.tolerance,
            "design": self.design,
            "decoupled": self.decoupled,
            "nominal_coupling": _nominal_record(self.coupling_record),
            "sample_time_s": float(self.plant.sample_time_s),
            "coupling_paths": sorted(f"{i}->{o}" for (i, o) in self.plant.paths if i != o),
            "noise_std_um": {ax: float(self.plant.noise_std_um.get(ax, 0.0)) for ax in self.axes},
            "quantum_um": float(self.plant.quantum_um),
            "creep_simulated": list(self.creep_axes),
            "axes": {ax: s.to_dict() for ax, s in self.axes.items()},
            "experiments": {name: [m.to_dict() for m in ms] for name, ms in self.metrics.items()},
            "tracking": {name: [m.to_dict() for m in ms] for name, ms in self.tracking.items()},
            "tracking_without_compensator": {name: [m.to_dict() for m in ms]
                                             for name, ms in self.tracking_without_compensator.items()},
            "tracking_prefiltered": {name: [m.to_dict() for m in ms] for name, ms in self.tracking_prefiltered.items()},
        }


def _find(d: dict, keys: tuple[str, ...]):
    """First of ``keys`` in ``d`` or in its ``design`` / ``spec`` sub-objects."""
    for where in (d, d.get("design") if isinstance(d.get("design"), dict) else {},
                  d.get("spec") if isinstance(d.get("spec"), dict) else {}):
        for k in keys:
            if k in where and isinstance(where[k], (int, float)) and not isinstance(where[k], bool):
                return float(where[k])
    return None


def controller_spec(controller) -> tuple[float | None, float | None, str | None]:
    """The settling-time spec, its band and the design choice written in a controller's extra keys.

    Looks at the top-level extra keys, then at those of each axis, in the
    object itself and in a ``design`` or ``spec`` sub-object.

    Returns
    -------
    settling_time_s, settling_band, design : float or None, float or None, str or None
    """
    places = [controller.extra] + [controller.axes[ax].extra for ax in controller.axes]
    ts = band = None
    design = None
    for p in places:
        if ts is None:
            ts = _find(p, ("settling_time_s", "settling_time"))
        if band is None:
            band = _find(p, ("settling_band",))
        if design is None:
            sub = p.get("design")
            if isinstance(sub, dict) and isinstance(sub.get("method"), str):
                design = sub["method"]
            elif isinstance(sub, str):
                design = sub
    return ts, band, design


def build_plant(model: dict, sample_time_s: float, *, resample: bool = False, axes=None):
    """The coupled plant of a model file at the controller's sample time.

    Parameters
    ----------
    model : dict
        A MODEL.json document (every axis with hysteresis and dynamics; coupling paths where present).
    sample_time_s : float
        The controller's sample time.
    resample : bool
        Allow a model fitted at another sample time: D(s) is continuous, so it is
        re-sampled by ZOH; the hysteresis delays are converted to the new period.
    axes : sequence of str, optional
        The axes that must be there (the controller's); every axis of the model by default.

    Raises
    ------
    ModelError
        When the model lacks an axis, or states another sample time and ``resample`` is false.
    """
    from piezo_ident.simulate.plant import Cantilever, PlantPath

    if not isinstance(model, dict) or not isinstance(model.get("axes"), dict):
        raise ModelError("the model has no 'axes' object")
    for ax in (tuple(model["axes"]) if axes is None else tuple(axes)):
        sec = model["axes"].get(ax)
        if not isinstance(sec, dict) or "hysteresis" not in sec or "dynamics" not in sec:
            sec = sec if isinstance(sec, dict) else {}
            missing = [p for p in ("hysteresis", "dynamics") if p not in sec]
            raise ModelError(f"the model has no {' and no '.join(missing)} for axis {ax}, which validate needs "
                             f"to simulate it; {next_fit(sec, missing[0])}")
    ts_model = model_sample_time(model)
    if ts_model is not None and not math.isclose(ts_model, sample_time_s, rel_tol=1e-9):
        if not resample:
            raise ModelError(f"the controller runs at a sample time of {sample_time_s:g} s but the model was "
                             f"fitted at {ts_model:g} s; synthesise the controller at the model's sample time "
                             f"(synth-imc without --sample-time) or re-sample the model at the controller's "
                             f"(validate --resample)")
    plant = Cantilever.from_model(model, sample_time_s=sample_time_s, axes=axes)
    paths = {}
    for key, path in plant.paths.items():
        # the experiments start with the actuator resting at its operating voltage (0 V on a bipolar amplifier),
        # not in the state of the first sample of the recording the model was fitted from (a sine starting at
        # 5 V left an 11.8 µm kick at k = 0)
        paths[key] = PlantPath(path.hysteresis.at_rest(operating_voltage(plant.limits(key[0]))), path.dynamics)
    plant = Cantilever(paths=paths, sample_time_s=sample_time_s, noise_std_um=plant.noise_std_um,
                       quantum_um=plant.quantum_um, voltage_limits_v=plant.voltage_limits_v, axes=plant.axes)
    if creep_axes(model, plant.axes):
        from piezo_ident.simulate.creep import creeping_plant

        # the device creeps as the model says: every path into such an axis is D(s) C(s) / C(0), exactly
        plant = creeping_plant(plant, model)
    return plant


def creep_axes(model: dict, axes) -> tuple:
    """The axes among ``axes`` whose model section has a ``creep`` (simulated by :func:`build_plant`)."""
    return tuple(a for a in axes if isinstance(model["axes"].get(a), dict) and model["axes"][a].get("creep"))


def _warn_saturation(controller, exps: dict) -> None:
    """Warn when the controller's voltage reaches its limits: the linear IMC analysis does not hold there."""
    import warnings

    from piezo_ident.errors import PiezoIdentWarning

    for name, e in exps.items():
        for ax in controller.axes:
            lo, hi = controller.axes[ax].voltage_limits_v
            u = e.result.u[ax]
            hit = np.flatnonzero((u <= lo) | (u >= hi))
            if hit.size:
                warnings.warn(f"the {ax} voltage reaches its limit [{lo:g}, {hi:g}] V in the {name} experiment "
                              f"(first at t = {e.result.t[hit[0]] * 1e3:.1f} ms, {hit.size} samples): the loop "
                              f"saturates there", PiezoIdentWarning, stacklevel=3)


def _static_limit(m: StepMetrics, tol: float, noise_um: dict) -> float:
    """``tol`` of the settling band, but never below one sensor-noise standard deviation."""
    return max(tol * m.band * abs(m.size_um), float(noise_um.get(m.axis, 0.0)))


def _criteria(metrics: dict, spec_s: float, tol: float, noise_um: dict, sample_time_s: float,
              design: str | None = None, design_reasons: dict | None = None) -> list[str]:
    """One sentence per (experiment, axis, criterion) missed: the worst step, and how many more."""
    # settling times are whole samples: half a sample of slack keeps the verdict off float rounding
    limit = (1.0 + tol) * spec_s + 0.5 * sample_time_s
    groups: dict[tuple, list] = {}
    for name, ms in metrics.items():
        for m in ms:
            if not m.settled or m.settling_time_s > limit:
                groups.setdefault((name, m.axis, m.kind, "settling"), []).append(m)
            if abs(m.static_error_um) > _static_limit(m, tol, noise_um):
                groups.setdefault((name, m.axis, m.kind, "static"), []).append(m)
    reasons = []
    for (name, ax, kind, crit), ms in groups.items():
        if crit == "settling":
            m = max(ms, key=lambda x: x.settling_time_s)
        else:
            m = max(ms, key=lambda x: abs(x.static_error_um) / abs(x.size_um))
        what = (f"the {m.size_um:.3g} µm {ax} step" if kind == "reference"
                else f"the {m.size_um:.3g} µm output disturbance on {ax}")
        where = "" if name.startswith("step_") else f" of the {name} experiment (t = {m.step_time_s * 1e3:.1f} ms)"
        if name == "series":
            where = where[:-1] + ", both axes stepping: the coupling adds to the transient)"
        more = f" (and {len(ms) - 1} more of its {ax} steps)" if len(ms) > 1 else ""
        band = f"{m.band:.0%} band"
        if crit == "settling" and not m.settled:
            reasons.append(f"{what}{where} does not settle in the {band} within the run{more}")
        elif crit == "settling":
            verb = "settles" if kind == "reference" else "is rejected"
            reasons.append(f"{what}{where} {verb} in {m.settling_time_s * 1e3:.1f} ms ({band}), more than "
                           f"{tol:.0%} over the {spec_s * 1e3:.3g} ms spec{more}")
        else:
            reasons.append(f"{what}{where} leaves a static error of {m.static_error_um:.3g} µm "
                           f"(limit {_static_limit(m, tol, noise_um):.3g} µm){more}")
    if design == "static" and any(k[3] == "settling" for k in groups):
        said = [f"axis {ax}: {r}" for ax, r in (design_reasons or {}).items() if r]
        reasons += said or ["the static design (Q = F/K, paper eq. 10) leaves the plant's own dynamics in the "
                            "loop (T = F·D), so the loop is slower than the filter F; use the full design"]
    return reasons


def _nominal_record(rec) -> dict | None:
    if not isinstance(rec, dict):
        return None
    return {k: rec.get(k) for k in ("nominal_peak", "nominal_peak_decentralised", "target") if k in rec}


def nominal_coupling(controller) -> dict:
    """``{step axis: predicted coupling peak}`` that synth-imc wrote into a controller (``coupling.nominal_peak``)."""
    rec = controller.extra.get("coupling")
    peaks = rec.get("nominal_peak") if isinstance(rec, dict) else None
    if not isinstance(peaks, dict):
        return {}
    return {ax: float(v) for ax, v in peaks.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}


def _summaries(metrics: dict, axes, nominal: dict | None = None) -> dict:
    nominal = nominal or {}
    out = {}
    for ax in axes:
        own = metrics[f"step_{ax}"][0]
        mine = [m for ms in metrics.values() for m in ms if m.axis == ax]
        refs = [m for m in mine if m.kind == "reference"]
        dist = [m for m in mine if m.kind == "disturbance"]
        out[ax] = AxisSummary(
            axis=ax, step_um=own.size_um, settling_time_s=own.settling_time_s,
            worst_settling_time_s=max(m.settling_time_s for m in mine),
            static_error_um=own.static_error_um,
            worst_static_error_um=max((m.static_error_um for m in refs), key=abs),
            overshoot_pct=own.overshoot_pct, undershoot_pct=own.undershoot_pct,
            coupling_peak_um=own.coupling_peak_um, coupling_peak_ratio=own.coupling_peak_ratio,
            static_coupling_um=own.static_coupling_um,
            disturbance_settling_time_s=max(m.settling_time_s for m in dist) if dist else math.nan,
            nominal_coupling_peak_ratio=nominal.get(ax), coupling=dict(own.coupling))
    return out


def validate_controller(controller, model: dict, *, rng: np.random.Generator | None = None,
                        settling_time_s: float | None = None, settling_band: float | None = None,
                        tolerance: float = 0.10, resample: bool = False, step_um: dict | None = None,
                        segment_s: float | None = None, ideal_sensor: bool = False, steps_um: dict | None = None,
                        reference: dict | None = None, scan: dict | None = None) -> ValidationResult:
    """Validate a controller on the coupled nonlinear plant of a model file, any number of axes.

    Parameters
    ----------
    controller : Controller
        The controller (docs/realtime-loop.md); the model must hold every one of its axes.
    model : dict
        The MODEL.json document; its coupling paths, sensor noise and quantisation
        and voltage limits are part of the simulated plant.
    rng : numpy.random.Generator, optional
        Sensor noise; ``numpy.random.default_rng(0)`` when omitted.
    settling_time_s : float, optional
        The spec; by default the one written in the controller (its design keys).
    settling_band : float, optional
        Relative band of the spec; by default the controller's, else 0.05 (5 %).
    tolerance : float
        Relative margin on the spec before the validation fails (0.10 = 10 %).
    resample : bool
        Accept a model stated at another sample time (see :func:`build_plant`).
    step_um : dict, optional
        Step sizes per axis; the paper's 23 and 11 µm by default.
    segment_s : float, optional
        Length of each step segment; ``max(5 spec, 0.1 s)`` by default.
    ideal_sensor : bool
        No sensor noise and no quantisation (``rng`` unused): the model's own, nominal result.
    steps_um : dict, optional
        The user's steps: ``{axis: [size µm, ...]}``, each a step from rest, judged like the paper's.
    reference : dict, optional
        The user's reference ``{axis: r_k}`` (µm from rest, at the controller's sample time,
        :func:`piezo_ident.simulate.tracking.read_reference`): its tracking is measured, not judged.
    scan : dict, optional
        ``{'kind': 'triangle' | 'sine', 'frequency_hz': F, 'amplitude_um': A or None, 'axes': [...] or None}``:
        a scan of each axis in turn (the others at rest), ``A`` about the rest deflection (default 40 % of
        the axis's range: a scan over 80 % of it); measured with the compensator and without it.

    Returns
    -------
    ValidationResult

    Raises
    ------
    ModelError
        When the model lacks an axis, the sample times differ, the controller lacks an axis, or an axis
        states no voltage limits while its fits' inputs went beyond the assumed ±10 V
        (:func:`piezo_ident.io.limits.check_model_limits`).
    InputError
        When no settling-time spec is known or the spec, band or tolerance is not usable.

    References
    ----------
    Paper section IV-D (fig. 9 and 10), eq. 9.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    axes = tuple(controller.axes)
    spec_c, band_c, design = controller_spec(controller)
    spec = settling_time_s if settling_time_s is not None else spec_c
    if spec is None:
        raise InputError("the controller does not state its settling-time spec; give one")
    band = settling_band if settling_band is not None else (band_c if band_c is not None else DEFAULT_BAND)
    ts = float(controller.sample_time_s)
    if not (math.isfinite(spec) and spec > 0):
        raise InputError(f"the settling time must be a positive number of seconds, not {spec!r}")
    if spec < 3 * ts:
        raise InputError(f"the settling time {spec:g} s is shorter than three samples of {ts:g} s")
    if not (0.0 < band < 1.0):
        raise InputError(f"the settling band must be between 0 and 1, not {band:g}")
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise InputError(f"the tolerance must be a non-negative number, not {tolerance:g}")
    plant = build_plant(model, ts, resample=resample, axes=axes)
    extra = [a for a in model["axes"] if a not in axes and isinstance(model["axes"][a], dict)
             and "dynamics" in model["axes"][a]]
    if extra:
        raise ModelError(f"the model has axis {', '.join(extra)} but the controller does not; design the controller "
                         f"for every axis of the model (synth-imc does by default)")
    # the plant is clipped to the model's limits, the controller to its own: say when they are not the
    # amplifier the model was fitted on, or not the same
    for ax in axes:
        check_model_limits(model, ax)
    warn_controller_limits({ax: controller.axes[ax].voltage_limits_v for ax in axes},
                           {ax: plant.limits(ax) for ax in axes})
    exps: dict[str, Experiment] = paper_experiments(controller, plant, settling_time_s=spec,
                                                    rng=None if ideal_sensor else rng,
                                                    step_um=step_um, segment_s=segment_s)
    noise_rng = None if ideal_sensor else rng
    if steps_um:
        from piezo_ident.simulate.tracking import step_size_experiments

        exps.update(step_size_experiments(controller, plant, steps_um, settling_time_s=spec, rng=noise_rng))
    tracking, tracking_off, tracking_pre, tracking_runs = _tracking(controller, plant, reference, scan, noise_rng)
    _warn_saturation(controller, exps)
    metrics: dict[str, list[StepMetrics]] = {
        name: [step_metrics(e.result, ev, band=band) for ev in e.events] for name, e in exps.items()}
    exps.update(tracking_runs)     # runs without steps: measured by their tracking, kept for the figures
    design_reasons = {}
    for ax in axes:
        nominal = controller.axes[ax].extra.get("nominal")
        if isinstance(nominal, dict) and isinstance(nominal.get("reason"), str):
            design_reasons[ax] = nominal["reason"]
    reasons = _criteria(metrics, spec, tolerance, plant.noise_std_um, ts, design, design_reasons)
    return ValidationResult(passed=not reasons, reasons=tuple(reasons), settling_time_s=float(spec),
                            settling_band=float(band), tolerance=float(tolerance),
                            axes=_summaries(metrics, axes, nominal_coupling(controller)), metrics=metrics, experiments=exps,
                            plant=plant, creep_axes=creep_axes(model, axes), design=design,
                            decoupled=bool(getattr(controller, "is_mimo", False)),
                            coupling_record=controller.extra.get("coupling")
                            if isinstance(controller.extra.get("coupling"), dict) else None,
                            tracking=tracking, tracking_without_compensator=tracking_off,
                            tracking_prefiltered=tracking_pre)


def _tracking(controller, plant, reference, scan, rng) -> tuple[dict, dict, dict, dict]:
    """The user's reference and scans, measured (the scans also without the compensator, and prefiltered)."""
    from piezo_ident.simulate import tracking as tr

    with_c, without, pre = {}, {}, {}
    experiments = {}
    if reference:
        e = tr.reference_experiment(controller, plant, reference, rng=rng)
        experiments[e.name] = e
        ts = float(plant.sample_time_s)
        with_c[e.name] = []
        for ax in reference:
            f = tr.dominant_frequency(reference[ax], ts)
            start = int(round(1.0 / (f * ts))) if f is not None else 0
            with_c[e.name].append(tr.tracking_metrics(e, ax, tr.span_um(plant, ax), start=start, frequency_hz=f))
    if scan:
        axes = scan.get("axes") or list(controller.axes)
        line = tr.without_compensator(controller, plant)
        for ax in axes:
            if ax not in controller.axes:
                raise InputError(f"the scan names axis {ax}, which the controller does not have "
                                 f"(its axes: {', '.join(controller.axes)})")
            amp = scan.get("amplitude_um") or 0.4 * tr.span_um(plant, ax)
            f = float(scan["frequency_hz"])
            for ctrl, out in ((controller, with_c), (line, without)):
                e = tr.scan_experiment(ctrl, plant, ax, scan["kind"], f, float(amp), rng=rng)
                out[e.name] = [tr.scan_metrics(e, plant, ax, f)]
                if ctrl is controller:
                    experiments[e.name] = e
            if getattr(controller, "feedback", True):
                e = tr.scan_experiment(controller, plant, ax, scan["kind"], f, float(amp), rng=rng, prefilter=True)
                pre[e.name] = [tr.scan_metrics(e, plant, ax, f)]
    return with_c, without, pre, experiments


def _ratio(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:.2%}"


def _um(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:.3f}"


def format_table(result: ValidationResult) -> str:
    """The per-axis table printed by ``piezo-ident validate``."""
    spec_ms = result.settling_time_s * 1e3

    def ms(x: float) -> str:
        return "never" if not math.isfinite(x) else f"{x * 1e3:.1f}"

    head = (f"{'axis':<4} {'step µm':>7} {'settle ms':>9} {'spec ms':>7} {'worst ms':>8} {'static µm':>9} "
            f"{'over %':>6} {'under %':>7} {'coupl. peak':>11} {'nominal':>8} {'static coupl. µm':>16}")
    note = ("coupling: what the axis's step does to the other axis (peak / step; static in µm); nominal: the peak "
            "synth-imc predicted on the identified model"
            + (" (cross terms cancel the coupling paths)" if result.decoupled else ""))
    lines = [head]
    for ax, s in result.axes.items():
        nominal = "–" if s.nominal_coupling_peak_ratio is None else f"{s.nominal_coupling_peak_ratio:.2%}"
        lines.append(f"{ax:<4} {s.step_um:>7.3g} {ms(s.settling_time_s):>9} {spec_ms:>7.3g} "
                     f"{ms(s.worst_settling_time_s):>8} {s.static_error_um:>9.3f} {s.overshoot_pct:>6.2f} "
                     f"{s.undershoot_pct:>7.2f} {_ratio(s.coupling_peak_ratio):>10} {nominal:>8} "
                     f"{_um(s.static_coupling_um):>16}")
    lines.append(note)
    if len(result.axes) > 2:
        lines.append("coupling of every axis into every other (peak / step of the row's axis):")
        for ax, s in result.axes.items():
            cells = ", ".join(f"{o} {c['peak_ratio']:.3%}" for o, c in s.coupling.items())
            lines.append(f"  {ax} step -> {cells or 'no other axis at rest'}")
    return "\n".join(lines)


def format_tracking(result: ValidationResult) -> list[str]:
    """One line per user step (``steps_*``), and per axis of each reference and scan run: the tracking error,
    and without the compensator."""
    lines = []
    for name, ms in result.metrics.items():
        if name.startswith("steps_"):
            for m in ms:
                ts = "never" if not m.settled else f"{m.settling_time_s * 1e3:.1f} ms"
                lines.append(f"{m.size_um:.3g} µm step on {m.axis}: settles in {ts}, overshoot {m.overshoot_pct:.2f} %, "
                             f"static error {m.static_error_um * 1e3:.2g} nm")
    for name, ms in result.tracking.items():
        for m in ms:
            line = (f"{name} {m.axis}: tracking error RMS {m.rms_error_um:.3g} µm ({m.rms_error_of_range:.2%} of the "
                    f"{m.range_um:.3g} µm range), max {m.max_error_um:.3g} µm ({m.max_error_of_range:.2%})")
            if m.amplitude_ratio is not None:
                line += (f"; at {m.frequency_hz:.4g} Hz amplitude ratio {m.amplitude_ratio:.4f}, phase lag "
                         f"{m.phase_lag_deg:.2f}°")
            off = [x for x in result.tracking_without_compensator.get(name, []) if x.axis == m.axis]
            if off:
                line += f"; without the compensator RMS {off[0].rms_error_of_range:.2%} of the range"
            pre = [x for x in result.tracking_prefiltered.get(name, []) if x.axis == m.axis]
            if pre:
                line += (f"; with the scan prefiltered (the loop's lag inverted over the period) RMS "
                         f"{pre[0].rms_error_of_range:.2%}, max {pre[0].max_error_of_range:.2%}")
            lines.append(line)
    return lines
