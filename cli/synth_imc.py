"""`piezo-ident synth-imc`: the IMC controller of every axis from a settling-time spec (docs/realtime-loop.md)."""

from __future__ import annotations

import click

from .common import PiezoCommand, emit, json_option, writable_file


def _pct(x: float) -> str:
    return f"{100.0 * x:.2f} %"


def _pct3(x: float) -> str:
    """A small fraction in % to three significant digits (coupling peaks: 0.0913 %, 1.68 %)."""
    return "< 0.0001 %" if abs(x) < 1e-6 else f"{100.0 * x:.3g} %"


def _prediction_text(p) -> list[str]:
    """The loop simulation on the model: the validation's steps, and which step sizes reach the spec."""
    lines = ["loop simulated on the model (hysteresis, coupling, voltage limits, ideal sensor): what validate "
             "on this model measures"]
    for ax, a in p.axes.items():
        coupling = ", ".join(f"{o} {_pct3(c)}" for o, c in a["coupling"].items())
        lines.append(f"  {ax}: a {a['step_um']:.3g} µm step settles in {_ms(a['settling_time_s'])}, overshoot "
                     f"{a['overshoot_pct']:.2f} %, static error {a['static_error_um'] * 1e3:.2g} nm"
                     + (f"; moves {coupling} of the step" if coupling else ""))
        steps = p.steps.get(ax, [])
        ok = [s for s in steps if s.meets_spec]
        slow = [s for s in steps if not s.meets_spec]
        if steps:
            top = p.largest_step_meeting_spec(ax)
            head = (f"    steps up to {top:.3g} µm reach the spec" if top is not None and not slow
                    else (f"    steps of {', '.join(f'{abs(s.step_um):.3g}' for s in ok)} µm reach the spec"
                          if ok else "    no step studied reaches the spec"))
            tail = "; ".join(f"{abs(s.step_um):.3g} µm settles in {_ms(s.settling_time_s)}, overshoot "
                             f"{s.overshoot_pct:.2f} %" + (" (saturates)" if s.saturated else "") for s in slow)
            lines.append(head + (f"; {tail}" if tail else f" (studied: "
                                 f"{', '.join(f'{abs(s.step_um):.3g}' for s in steps)} µm)"))
    late = [f"{ax} ({_ms(a['settling_time_s'])})" for ax, a in p.axes.items()
            if not (a["settling_time_s"] is not None and a["settling_time_s"] <= p.limit_s)]
    if late:
        lines.append(f"  at the voltage limits the validation's step misses the spec on {', '.join(late)}: "
                     f"validate on this model will say MISSED")
    return lines


def _text(result, path: str, prediction) -> str:
    from piezo_ident.control.imc import format_apart

    lines = []
    s = result.summary()
    for ax, d in result.designs.items():
        a = s["axes"][ax]
        n = d.nominal
        ts = "never (within the record)" if a["settling_time_s"] is None else f"{a['settling_time_s'] * 1e3:.2f} ms"
        lines.append(f"axis {ax}: {d.design} design, tau = {d.tau_s * 1e3:.3f} ms, filter order {d.filter_order}, "
                     f"K = {d.static_gain:g}")
        lines.append(f"  nominal: settles in {ts} ({_pct(d.settling_band)} band, spec "
                     f"{d.settling_time_s * 1e3:.4g} ms), overshoot {_pct(n.overshoot)}, "
                     f"undershoot {_pct(n.undershoot)}, static error {n.static_error:.1e}")
        r = d.robustness
        rob = (f"  robustness: stable for any multiplicative model error below {_pct(r.min_tolerated)} at every "
               f"frequency (min of 1/|T| at {r.min_tolerated_at_rad_s / (2 * 3.141592653589793):.3g} Hz)")
        if r.margin is not None:
            rob += (f"; {r.margin:.3g}x the fit's 1-sigma uncertainty at worst "
                    f"({r.margin_at_rad_s / (2 * 3.141592653589793):.4g} Hz)")
        lines.append(rob)
        if d.voltage is not None:
            v = d.voltage
            peak = format_apart(v.peak_u_v, v.voltage_limits_v[1])[0]
            top, step = format_apart(v.max_step_um, v.step_um)
            axis_ctrl = result.controller.axes.get(ax)
            slew = getattr(axis_ctrl, "reference_slew_um_per_s", None)
            lines.append(f"  voltage: a full-range step of {step} µm peaks at {peak} V"
                         + ("" if v.within_limits else f"; steps up to {top} µm stay within the limits")
                         + ("" if slew is None else
                            f" (as a step: behind its reference_slew of {slew / 1e3:.3g} µm/ms, see below)"))
        lines += _resonance_lines(d)
        if not n.meets_spec:
            lines.append(f"  MISSES THE SPEC: {n.reason}")
        elif not d.robust:
            lines.append(f"  NOT ROBUST: {d.resonance.reason}")
    lines += _coupling_text(result)
    lines += _prediction_text(prediction)
    lines.append(f"wrote {path} (version {result.controller.version}, sample time "
                 f"{result.controller.sample_time_s * 1e3:.4g} ms)")
    if not result.meets_spec:
        lines.append("the design misses the settling-time spec, nominally or with a mode off by its "
                     "uncertainty (see above)")
    if not result.meets_coupling_target:
        lines.append("the linearised coupling misses the coupling target (see above)")
    return "\n".join(lines)


def _ms(x) -> str:
    return "never" if x is None or x == float("inf") else f"{x * 1e3:.3g} ms"


def _resonance_lines(d) -> list[str]:
    """One line per mode of D(s): what the design did with it and the worst loop with it moved."""
    r = d.resonance
    if r is None:
        return []
    c = r.check
    lines = [f"  modes: each checked with its frequency and damping moved over its uncertainty "
             f"({len(c.cases) - 1} perturbed loops)"]
    for m in r.modes:
        mode = m.mode
        fit = ("no uncertainty stated" if mode.frequency_std is None else
               f"fit ±{100 * mode.frequency_std / mode.frequency_rad_s:.2g} % (1 sigma)")
        ws = None if m.worst_settling_time_s == float("inf") else m.worst_settling_time_s
        lines.append(f"    {mode.frequency_hz:.4g} Hz, zeta {mode.damping:.3g} ({fit}; checked "
                     f"±{100 * mode.frequency_error:.3g} %, zeta ±{mode.damping_error:.2g}): {m.treatment}; "
                     f"worst loop settles in {_ms(ws)}, overshoot {_pct(m.worst_overshoot)}")
    ws = None if c.worst_settling_time_s == float("inf") else c.worst_settling_time_s
    verdict = "robust" if r.robust else "not robust"
    lines.append(f"  {verdict}: worst perturbed loop settles in {_ms(ws)} (spec {d.settling_time_s * 1e3:.4g} ms "
                 f"+ {100 * r.tolerance:.0f} %), overshoot at most {_pct(c.worst_overshoot)} "
                 f"(limit {_pct(r.max_overshoot)})")
    return lines


def _cross_margin(fraction: float) -> str:
    """The tolerated relative error of the cross paths in words ("any" where no finite error destabilises)."""
    if not fraction < 1e6:
        return "of any size (the loop stays stable whatever the cross paths are)"
    return f"below {100 * fraction:.3g} %"


def _coupling_state(c) -> str:
    """Whether the cross terms were made, and whether they lower the predicted coupling."""
    if not c.decoupled:
        return "not cancelled (--decouple off)"
    lower = any(c.predicted[ax] < 0.9 * c.predicted_decentralised[ax] for ax in c.predicted
                if ax in c.predicted_decentralised)
    if lower:
        return f"cancelled by cross terms ({_size(c)} IMC)"
    return f"cross terms made ({_size(c)} IMC), but they do not lower the predicted peak (the cross paths are too weak or too uncertain to cancel)"


def _size(c) -> str:
    n = len(c.predicted)          # one predicted peak per stepped axis: every axis of the design
    return f"{n}x{n}"


def _coupling_text(result) -> list[str]:
    c = result.coupling
    if c is None:
        return []
    paths = ", ".join(f"U_{p.in_axis} -> {p.out_axis} {p.gain:.3g} µm/µm" for p in c.paths.values())
    lines = [f"coupling: {_coupling_state(c)}; "
             f"paths linearised in the compensated domain: {paths or 'none above the noise'}"]
    for ax, peak in c.predicted.items():
        others = [o for o in result.designs if o != ax]
        lines.append(f"  linearised peak of {', '.join(others) or 'the other axes'} for a {ax} step: {_pct3(peak)} "
                     f"of the step"
                     + (f" (without cross terms {_pct3(c.predicted_decentralised[ax])})" if c.decoupled else ""))
    if c.target is not None:
        lines.append(f"  target {_pct3(c.target)}: {'met' if c.meets_target else 'MISSED'}")
    if c.mimo is not None and c.mimo.robustness is not None:
        r = c.mimo.robustness
        hz = 1.0 / (2 * 3.141592653589793)
        lines.append(f"  {_size(c)} robustness: stable for output-multiplicative model errors below {_pct(r.small_gain_min)} "
                     f"(1/max sv(G^Q), worst at {r.small_gain_at_rad_s * hz:.3g} Hz); for independent relative errors "
                     f"of all the paths below {_pct(r.paths_min)} (structured singular value bound); for relative errors "
                     f"of the cross paths alone {_cross_margin(r.cross_min)}")
    else:
        lines.append(f"  coupled loop: max sv(Q (G - G^)) = {c.coupled_loop_gain:.3g} on the identified cross paths "
                     f"({'below 1: stable' if c.coupled_loop_gain < 1 else 'not below 1: stability not guaranteed'})")
    return lines


@click.command("synth-imc", cls=PiezoCommand)
@click.argument("model_path", metavar="MODEL.json", type=click.Path(dir_okay=False))
@click.option("--settling-time", "settling_time_s", type=float, required=True, metavar="S",
              help="Closed-loop settling time wanted, in s (e.g. 0.02).")
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False), callback=writable_file, metavar="CONTROLLER.json",
              help="Controller file to write (docs/realtime-loop.md).")
@click.option("--sample-time", "sample_time_s", type=float, default=None, metavar="T",
              help="Loop sample time in s (default: the model's).")
@click.option("--design", type=click.Choice(["full", "cancel", "static", "feedforward"]), default="full",
              show_default=True,
              help="full: invert the minimum-phase part of D (all-pass of the NMP zeros kept), cancelling a "
                   "lightly damped mode only where the loop meets the spec with the mode off by its uncertainty "
                   "(else a notch or a slower filter at the mode); cancel: invert every pole; "
                   "static: the paper's Q = F/K; feedforward: no sensor (feedback false), the full design's Q "
                   "and the creep's exact inverse filter the reference.")
@click.option("--settling-band", type=float, default=0.05, show_default=True, metavar="FRACTION",
              help="Settling band as a fraction of the step (0.05: the paper's 20 ms = 3 tau).")
@click.option("--decouple", type=click.Choice(["auto", "on", "off"]), default="auto", show_default=True,
              help="Cancel the coupling paths of MODEL.json with cross terms (the N×N IMC, controller version 2): "
                   "auto when the model has them; off gives the decentralised version-1 controller.")
@click.option("--coupling-target", type=float, default=None, metavar="FRACTION",
              help="Coupling peak allowed, as a fraction of the step (e.g. 0.003): exit 1 when the prediction "
                   "on the identified model misses it.")
@click.option("--limits-in-loop/--no-limits-in-loop", "forward", default=True, show_default=True,
              help="Write each axis's forward hysteresis model (controller version 3): the internal models see "
                   "the clipped voltage, so a step beyond the limits does not wind up; --no-limits-in-loop writes "
                   "the version-1/2 loop for targets that read only those (and refuses a spec the limits forbid).")
@click.option("--filters-at-limits/--spec-filters", "at_limits", default=True, show_default=True,
              help="With the limits in the loop, when a step saturates and misses the spec, limit the rate of "
                   "each such axis's reference (reference_slew, chosen by the studied steps on the model; where no "
                   "rate helps, a filter designed for a slower settling time); --spec-filters keeps "
                   "the spec's own filters and no limit.")
@json_option
def synth_imc(model_path: str, settling_time_s: float, output: str, sample_time_s: float | None, design: str,
              settling_band: float, decouple: str, coupling_target: float | None, forward: bool,
              at_limits: bool, as_json: bool) -> None:
    """Synthesise the IMC controller from a settling-time spec.

    Per axis: the hysteresis compensator (the exact PI inverse), the internal
    model Ĝ = K D sampled for the loop (strictly causal) and the IMC filter Q
    designed in discrete time, with the nominal settling time, overshoot,
    undershoot and robustness figure; each lightly damped mode of D(s) is
    checked with its frequency and damping moved over the fit's uncertainty
    (at least 3 % in frequency).  When MODEL.json holds coupling paths, the
    cross terms that cancel them (the N×N IMC, any number of axes), the
    coupling predicted on the identified model and the stability margins of
    the N×N loop.  Exit 1 when
    the design misses the spec, nominally or on such a perturbed plant, or the
    coupling target (the file is still written).
    """
    from piezo_ident.control.controller import save_controller
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.simulate.predict import synthesize_and_predict

    model = load_model(model_path)
    if design == "feedforward":
        _feedforward(model, settling_time_s, sample_time_s, settling_band, output, as_json)
        return
    res = synthesize_and_predict(model, settling_time_s, sample_time_s=sample_time_s, design=design,
                                 settling_band=settling_band, decouple=decouple, coupling_target=coupling_target,
                                 forward=forward, at_limits=at_limits)
    from piezo_ident.control.feedforward import with_creep

    # an identified creep goes into every internal model of its axis (and its inverse before Q), in sections
    save_controller(with_creep(res.controller, model), output)
    summary = dict(res.summary(), output=output, settling_time_s=settling_time_s, settling_band=settling_band)
    emit(summary, as_json, _text(res.synthesis, output, res.prediction))
    if not (res.meets_spec and res.meets_coupling_target):
        click.get_current_context().exit(1)


def _feedforward(model: dict, settling_time_s: float, sample_time_s, settling_band: float, output: str,
                 as_json: bool) -> None:
    """``--design feedforward``: design, write, summarise (docs/creep.md)."""
    from piezo_ident.control.controller import save_controller
    from piezo_ident.control.feedforward import design_feedforward

    ctrl = design_feedforward(model, settling_time_s, sample_time_s=sample_time_s, settling_band=settling_band)
    save_controller(ctrl, output)
    axes = {a: {"sections": int(ax.imc_controller.sos.shape[0]) if ax.imc_controller.sos is not None else 0,
                "creep": bool(model["axes"][a].get("creep"))} for a, ax in ctrl.axes.items()}
    lines = [f"axis {a}: feedforward only, reference filter in {d['sections']} sections"
             + (", the creep's exact inverse included" if d["creep"] else " (no creep in the model)")
             for a, d in axes.items()]
    lines.append(f"wrote {output} (version {ctrl.version}, feedback false: no sensor, no internal model)")
    emit({"design": "feedforward", "feedback": False, "version": ctrl.version, "axes": axes, "output": output,
          "settling_time_s": settling_time_s}, as_json, "\n".join(lines))
