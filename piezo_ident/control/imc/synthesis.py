"""The controller of docs/realtime-loop.md from a MODEL.json document: :func:`synthesize_controller`.

Per axis: the compensator (the tared hysteresis model's analytic inverse, eq. 4-5), the IMC design
of :mod:`piezo_ident.control.imc.design` on the axis's D(s), and the checks that need the whole
axis (the voltage a full-range step asks for, the fit's uncertainty against the tolerated error).
Any number of named axes (one stack, the paper's two, a three-axis stage). When the model holds
coupling paths, the cross terms of the N×N IMC that cancel every one of them
(:mod:`piezo_ident.control.imc.decouple`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

from piezo_ident.control.controller import AxisController, Controller, limits_in_loop
from piezo_ident.control.imc.decouple import CouplingResult, couple
from piezo_ident.control.imc.design import DOMAIN_NOTE, IMCDesign, design_imc, format_apart
from piezo_ident.control.imc.voltage import (MIN_FEASIBLE_STEP_SHARE, NEGLIGIBLE_STEP_LOSS, VoltageDemand, tared,
                                             voltage_demand)
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.io.limits import check_model_limits
from piezo_ident.io.modelfile import (axis_sample_time, check_model, delay_in_samples, get_section, hysteresis_delay_s,
                                      model_sample_time, operating_voltage, section_sample_time, voltage_limits)
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.threads import one_blas_thread


@dataclass(frozen=True)
class SynthesisResult:
    """The result of :func:`synthesize_controller`.

    Attributes
    ----------
    controller : Controller
        Ready for :func:`piezo_ident.control.controller.save_controller`.
    designs : dict
        ``{axis: IMCDesign}`` (the per-axis designs; with cross terms the controller's diagonal ``Q`` is
        scaled by ``coupling.mimo.diagonal_scale``).
    coupling : CouplingResult or None
        The coupling paths, the cross terms and the predicted coupling (None when the model has no coupling).
    """

    controller: Controller
    designs: dict
    coupling: CouplingResult | None = None

    @property
    def meets_spec(self) -> bool:
        """True when every axis meets the spec nominally and, with its modes moved over their uncertainty, robustly."""
        return all(d.meets_spec for d in self.designs.values())

    @property
    def meets_coupling_target(self) -> bool:
        """False when a stated coupling target is missed by the predicted coupling."""
        return self.coupling is None or self.coupling.meets_target

    def summary(self) -> dict:
        """Per-axis summary plus the overall verdict (for the CLI and ``--json``)."""
        s = {"sample_time_s": self.controller.sample_time_s, "meets_spec": self.meets_spec,
             "version": self.controller.version, "axes": {ax: d.summary() for ax, d in self.designs.items()}}
        if self.coupling is not None:
            s["coupling"] = self.coupling.summary()
        return s


#: a settling-time spec from this long on (s) is most likely milliseconds typed as seconds: said, not refused
LONG_SPEC_S = 1.0


def synthesize_controller(model: dict, settling_time_s: float, *, sample_time_s: float | None = None,
                          design: str = "full", settling_band: float = 0.05, axes=None, decouple: str = "auto",
                          coupling_target: float | None = None, forward: bool = False,
                          axis_settling_time_s: dict | None = None) -> SynthesisResult:
    """The controller of docs/realtime-loop.md from a MODEL.json document and a settling-time spec.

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
    design : {'full', 'cancel', 'static'}
        See :func:`piezo_ident.control.imc.design.design_imc`.
    settling_band : float
        Fraction of the step (default 0.05).
    axes : sequence of str, optional
        Axes to design, any number; by default every axis of the model, in its order.
    decouple : {'auto', 'on', 'off'}
        Cross terms of the N×N IMC that cancel the model's coupling paths (docs/realtime-loop.md, version 2):
        ``'auto'`` when the model holds them, ``'on'`` required, ``'off'`` the decentralised version-1
        controller (:func:`piezo_ident.control.imc.decouple.couple`).
    coupling_target : float, optional
        Coupling peak allowed (fraction of the step): warns when the prediction misses it.
    forward : bool
        The limits in the loop (docs/realtime-loop.md, version 3): every axis carries ``forward``, the tared
        hysteresis its compensator inverts, so that the internal models see the voltage the amplifier gave
        and the loop does not wind up when a step asks for more than the limits.  Then a spec faster than
        the limits allow for large steps is not refused: those steps reach the target as fast as the limits
        let them (:func:`piezo_ident.simulate.predict.predict` measures which steps meet the spec).  False:
        the version-1/2 loop, which winds up at the limits, and such a spec is refused (the library's
        default, which keeps the files of earlier releases; ``synth-imc`` writes version 3 unless told not to).
    axis_settling_time_s : dict, optional
        ``{axis: s}``: the settling time an axis's filter is designed for, when it differs from the spec (the
        choice at the limits, :func:`piezo_ident.simulate.limits_choice.synthesize_at_limits`); the spec the
        loop is judged by stays ``settling_time_s``.

    Returns
    -------
    SynthesisResult

    Raises
    ------
    ModelError
        A missing or unusable section, a hysteresis that cannot be inverted, no sample time
        anywhere, axes fitted at different sample times with none given, a spec the design
        cannot reach, or a spec so fast that even a tenth of the full-range step saturates; with
        cross terms, coupling paths fitted at another sample time than the direct paths.

    Warns
    -----
    PiezoIdentWarning
        The sample time differs from the model's; a hysteresis delay that is not a whole number
        of the new samples; a full-range step that saturates the voltage; a fit uncertainty larger
        than the tolerated model error; a missed spec (static); a spec the loop misses with a mode moved
        over its uncertainty (the reason says what would meet it); a predicted coupling above the target;
        a settling time of :data:`LONG_SPEC_S` or more (milliseconds typed as seconds, most likely).
    """
    with one_blas_thread():
        model = check_model(model)
        axes = tuple(model["axes"]) if axes is None else tuple(axes)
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

        spec = float(settling_time_s)
        if math.isfinite(spec) and spec >= LONG_SPEC_S:
            warnings.warn(f"a settling time of {spec:g} s is long for a piezo stage (the loop would be thousands of "
                          f"times slower than the device); settling times are in seconds: {spec:g} ms is "
                          f"{spec * 1e-3:g}", PiezoIdentWarning, stacklevel=2)
        designs, axis_ctrl, tared_by_axis, limits_by_axis = {}, {}, {}, {}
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
            check_model_limits(model, ax)
            limits = voltage_limits(sec, ax)
            u_op = operating_voltage(limits)
            hyst = tared(hyst.at_rest(u_op), u_op)
            comp = hyst.inverse()
            tared_by_axis[ax], limits_by_axis[ax] = hyst, limits
            try:
                k = float(sec.get("compensated_gain", 1.0))
            except (TypeError, ValueError):
                raise ModelError(f"axes.{ax}.compensated_gain must be a number, not "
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
            spec_ax = float((axis_settling_time_s or {}).get(ax, settling_time_s))
            d = design_imc(dyn, spec_ax, ts, design=design, settling_band=settling_band, static_gain=k,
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
                if share < MIN_FEASIBLE_STEP_SHARE and not forward:
                    raise ModelError(f"a settling time of {settling_time_s * 1e3:.4g} ms is faster than the loop can "
                                     f"reach within the voltage limits ({sentence}); ask for a slower settling time")
                warnings.warn(sentence + ("; larger steps saturate and reach the target as fast as the limits let "
                                          "them (the limits are in the loop: no windup)" if forward else
                                          "; larger steps saturate and settle more slowly"), PiezoIdentWarning,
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
            elif not d.robust:
                warnings.warn(f"axis {ax}: {d.resonance.reason}", PiezoIdentWarning, stacklevel=2)
            designs[ax] = d
            axis_ctrl[ax] = AxisController(compensator=comp, voltage_limits_v=limits, imc_controller=d.imc_controller,
                                           internal_model=d.internal_model, extra=d.to_dict())
        axis_ctrl, coupling = couple(model, designs, axis_ctrl, tared_by_axis, limits_by_axis, ts, ax_ts,
                                     decouple=decouple, coupling_target=coupling_target)
        extra = {"design": {"method": design, "domain": "discrete", "why": DOMAIN_NOTE,
                            "settling_time": float(settling_time_s), "settling_band": float(settling_band),
                            "sample_time": ts, "model_sample_time": {a: t for a, t in ax_ts.items()},
                            "meets_spec": all(d.meets_spec for d in designs.values()),
                            "decouple": decouple}}
        if coupling is not None:
            extra["coupling"] = coupling.to_dict()
        extra["design"]["limits_in_loop"] = bool(forward)
        controller = Controller(sample_time_s=ts, axes=axis_ctrl, extra=extra)
        if forward:
            controller = limits_in_loop(controller)
        return SynthesisResult(controller=controller, designs=designs, coupling=coupling)


def _with_voltage(d: IMCDesign, vd: VoltageDemand) -> IMCDesign:
    return replace(d, voltage=vd)

