"""What synth-imc predicts, measured by the loop simulation on the identified model: :func:`synthesize_and_predict`.

The design (:func:`piezo_ident.control.imc.synthesize_controller`) works on the linear, compensated
model: its settling time is that of ``T = F Ĝ₊`` and its coupling that of the cross paths linearised.
The loop the target runs is not linear: the compensator inverts a hysteresis the device's coupling
paths do not share (what remains of ``H_ao ∘ H_o⁻¹`` after its line is a disturbance), and the
voltage limits clip large steps.  So the numbers synth-imc reports as its prediction are measured
here, by the same experiments and metrics :func:`piezo_ident.simulate.validate.validate_controller`
runs, on the identified model itself (hysteretic, coupled, clipped) with an ideal sensor: the
"nominal" result, which ``validate`` on the same model then reproduces up to its sensor noise.

Beside it, per axis, steps of several sizes (:data:`STEP_FRACTIONS` of what the axis reaches from
rest, and the validation's own step): which of them settle within the spec, and what the others get.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from piezo_ident.errors import PiezoIdentWarning

from piezo_ident.simulate.limits_choice import STEP_FRACTIONS, synthesize_at_limits

__all__ = ["STEP_FRACTIONS", "StepSize", "Prediction", "predict", "PredictedSynthesis", "synthesize_and_predict"]


@dataclass(frozen=True)
class StepSize:
    """One step of one axis in the loop simulation on the model.

    ``meets_spec``: settles within the spec plus the tolerance, with a static error within the tolerance
    of the band (the validation's criteria); ``saturated``: the voltage reached a limit on the way.
    """

    axis: str
    step_um: float
    settling_time_s: float
    overshoot_pct: float
    static_error_um: float
    saturated: bool
    meets_spec: bool

    def to_dict(self) -> dict:
        return {"axis": self.axis, "step_um": self.step_um,
                "settling_time_s": self.settling_time_s if math.isfinite(self.settling_time_s) else None,
                "overshoot_pct": self.overshoot_pct, "static_error_um": self.static_error_um,
                "saturated": self.saturated, "meets_spec": self.meets_spec}


@dataclass(frozen=True)
class Prediction:
    """The loop simulation of a controller on its own model (ideal sensor).

    Attributes
    ----------
    axes : dict
        ``{axis: {'step_um', 'settling_time_s', 'overshoot_pct', 'static_error_um', 'coupling_peak_ratio',
        'coupling': {other: peak / step}}}``, the validation's single-axis steps.
    steps : dict
        ``{axis: [StepSize, ...]}``, the study of step sizes.
    limit_s : float
        The settling time a step must reach to meet the spec (spec + tolerance, half a sample).
    """

    axes: dict
    steps: dict = field(default_factory=dict)
    limit_s: float = math.nan

    def coupling_peaks(self) -> dict:
        """``{step axis: peak of the axis moved most / step}`` (the convention of ``coupling.nominal_peak``)."""
        return {a: s["coupling_peak_ratio"] for a, s in self.axes.items() if s["coupling_peak_ratio"] is not None}

    def largest_step_meeting_spec(self, axis: str) -> float | None:
        """The largest studied step of ``axis`` that settles within the spec (µm), None when none does."""
        ok = [abs(s.step_um) for s in self.steps.get(axis, []) if s.meets_spec]
        return max(ok) if ok else None

    def to_dict(self) -> dict:
        return {"method": "loop simulation on the model (hysteresis, coupling, voltage limits; ideal sensor), "
                          "the validation's experiments and metrics",
                "axes": self.axes, "limit_s": self.limit_s,
                "steps": {a: [s.to_dict() for s in ss] for a, ss in self.steps.items()}}


def _finite(x: float):
    return float(x) if math.isfinite(x) else None


def predict(controller, model: dict, *, settling_time_s: float | None = None, settling_band: float | None = None,
            tolerance: float = 0.10, step_fractions=STEP_FRACTIONS) -> Prediction:
    """The loop simulation of ``controller`` on ``model``: the validation's steps and a study of step sizes.

    Parameters
    ----------
    controller : Controller
    model : dict
        The MODEL.json document the controller was designed on (re-sampled at the controller's sample time
        when that differs, as the design was).
    settling_time_s, settling_band : float, optional
        The spec (default: the controller's).
    tolerance : float
        Relative margin on the spec (as :func:`piezo_ident.simulate.validate.validate_controller`).
    step_fractions : sequence of float
        Step sizes studied, as fractions of each axis's reach (empty: no study).

    Returns
    -------
    Prediction
    """
    from piezo_ident.simulate.experiments import reachable_um, step_experiment
    from piezo_ident.simulate.metrics import step_metrics
    from piezo_ident.simulate.validate import validate_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        v = validate_controller(controller, model, settling_time_s=settling_time_s, settling_band=settling_band,
                                tolerance=tolerance, ideal_sensor=True, resample=True)
    axes = {}
    for a, s in v.axes.items():
        axes[a] = {"step_um": s.step_um, "settling_time_s": _finite(s.settling_time_s),
                   "overshoot_pct": s.overshoot_pct, "static_error_um": s.static_error_um,
                   "coupling_peak_ratio": _finite(s.coupling_peak_ratio),
                   "coupling": {o: c["peak_ratio"] for o, c in s.coupling.items()}}
    ts = float(controller.sample_time_s)
    limit = (1.0 + tolerance) * v.settling_time_s + 0.5 * ts
    plant = v.plant
    steps = {}
    seg = max(5.0 * v.settling_time_s, 0.1)
    pre = 0.1 * seg
    for a in v.axes:
        reach = reachable_um(plant, a)
        sizes = sorted({round(f * reach, 6) for f in step_fractions} | {round(v.axes[a].step_um, 6)}, key=abs)
        out = []
        lo, hi = controller.axes[a].voltage_limits_v
        for size in sizes:
            if size == 0.0:
                continue
            e = step_experiment(controller, plant, a, size, duration_s=pre + seg, step_time_s=pre)
            m = step_metrics(e.result, e.events[0], band=v.settling_band)
            u = e.result.u[a]
            sat = bool(np.any((u <= lo) | (u >= hi)))
            out.append(StepSize(axis=a, step_um=float(size), settling_time_s=m.settling_time_s,
                                overshoot_pct=m.overshoot_pct, static_error_um=m.static_error_um, saturated=sat,
                                meets_spec=bool(m.settled and m.settling_time_s <= limit
                                                and abs(m.static_error_um) <= tolerance * m.band * abs(size))))
        steps[a] = out
    return Prediction(axes=axes, steps=steps, limit_s=limit)


@dataclass(frozen=True)
class PredictedSynthesis:
    """:func:`synthesize_and_predict`: the synthesis, its controller carrying the prediction, the prediction."""

    synthesis: object
    controller: object
    prediction: Prediction

    @property
    def meets_spec(self) -> bool:
        return self.synthesis.meets_spec

    @property
    def meets_coupling_target(self) -> bool:
        c = self.synthesis.coupling
        if c is None or c.target is None:
            return True
        return all(p <= c.target for p in self.prediction.coupling_peaks().values())

    def summary(self) -> dict:
        s = self.synthesis.summary()
        s["prediction"] = self.prediction.to_dict()
        at_limits = self.controller.extra.get("design", {}).get("at_limits")
        if at_limits:
            s["at_limits"] = at_limits
        return s


def synthesize_and_predict(model: dict, settling_time_s: float, *, at_limits: bool = True,
                           **kwargs) -> PredictedSynthesis:
    """:func:`piezo_ident.control.imc.synthesize_controller`, then :func:`predict` on the same model.

    With the limits in the loop (``forward=True``) and ``at_limits``, each axis's filter is chosen by what
    the loop does at the voltage limits (:func:`piezo_ident.simulate.limits_choice.synthesize_at_limits`).

    The controller's ``prediction`` record holds the loop's numbers; its ``coupling.nominal_peak`` (what
    ``validate`` shows as "nominal") becomes the loop's coupling peaks, the linearised ones kept as
    ``coupling.linearised_peak``.

    Parameters
    ----------
    model : dict
        A MODEL.json document.
    settling_time_s : float
    at_limits : bool
        Choose the filters at the limits when a step of the study saturates and misses the spec (default);
        False: the spec's own filters.
    **kwargs
        Passed to :func:`~piezo_ident.control.imc.synthesize_controller`.

    Returns
    -------
    PredictedSynthesis
    """
    from piezo_ident.control.imc import synthesize_controller

    if at_limits and kwargs.get("forward"):
        syn, _ = synthesize_at_limits(model, settling_time_s, **kwargs)
    else:
        syn = synthesize_controller(model, settling_time_s, **kwargs)
    pred = predict(syn.controller, model, settling_band=kwargs.get("settling_band"))
    extra = dict(syn.controller.extra)
    extra["prediction"] = pred.to_dict()
    if isinstance(extra.get("coupling"), dict):
        rec = dict(extra["coupling"])
        rec["linearised_peak"] = rec.get("nominal_peak")
        rec["nominal_peak"] = pred.coupling_peaks()
        rec["nominal_paths"] = {f"{a}->{o}": p for a, s in pred.axes.items() for o, p in s["coupling"].items()}
        rec["nominal_peak_note"] = ("per step axis: the peak of the axis moved most over a step of this axis's "
                                    "reference, as a fraction of the step, by the loop simulation on the "
                                    "identified model (hysteresis, coupling, limits; ideal sensor); "
                                    "linearised_peak: the same on the cross paths linearised")
        rec["meets_target"] = rec.get("target") is None or all(p <= rec["target"] for p in rec["nominal_peak"].values())
        extra["coupling"] = rec
    controller = replace(syn.controller, extra=extra)
    return PredictedSynthesis(synthesis=syn, controller=controller, prediction=pred)
