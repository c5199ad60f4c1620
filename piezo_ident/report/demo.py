"""The report of a pipeline run: figures like the paper's, our numbers beside the paper's.

Written by :func:`piezo_ident.pipeline.run_pipeline`; the committed copy lives in
``reports/paper-cantilever/``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piezo_ident.report.common import (Section, figure_open_loop_steps, figure_static_characteristics, fixed_layout,
                                      format_ms, pyplot, save_figure, write_report)

AXES = ("y", "z")
#: hand about half the figures to the other interpreters of an interpreters block as they become free (False:
#: all of them here)
FIGURES_ELSEWHERE = True


def compensated_characteristics(controller, plant, amplitude_um: dict | None = None, n: int = 20000) -> dict:
    """Open-loop sines through the compensators into a plant (paper fig. 7).

    Each axis in turn gets a slow sine reference (``0.9 x`` its reachable range unless given) through its
    compensator, the other axis held at 0 µm.  Returns ``{input_axis: {'ref', 'y', 'z', 'u'}}`` and, per axis,
    the hysteresis (max |output - best line| in % of range) before and after compensation.
    """
    out = {}
    for ax in AXES:
        lo, hi = controller.axes[ax].voltage_limits_v
        path = plant.direct(ax).hysteresis
        reach = 0.9 * min(abs(float(path.output(np.array([hi]))[0] - path.offset)),
                          abs(float(path.output(np.array([lo]))[0] - path.offset)))
        amp = (amplitude_um or {}).get(ax, reach)
        k = np.arange(n)
        ref = amp * np.sin(2 * np.pi * k / (n / 1.25))  # 1.25 periods: the virgin curve and a full loop
        u = {a: np.zeros(n) for a in AXES}
        # the other axis gets its compensator's voltage for a 0 µm reference
        for a in AXES:
            c = controller.axes[a]
            u[a] = np.clip(c.compensator.output(ref if a == ax else np.zeros(n)), *c.voltage_limits_v)
        y = plant.simulate(u)  # noiseless: the figure shows the characteristic
        volt = 10.0 * np.sin(2 * np.pi * k / (n / 1.25))
        y_raw = plant.simulate({ax: volt, ("z" if ax == "y" else "y"): np.zeros(n)})
        out[ax] = {"ref": ref, "u": u, "y": y, "before_pct": _nonlinearity_pct(volt, y_raw[ax]),
                   "after_pct": _nonlinearity_pct(ref, y[ax]), "amplitude_um": amp}
    return out


def _nonlinearity_pct(x: np.ndarray, y: np.ndarray) -> float:
    """Max |y - best straight line in x| in % of the range of y, after the virgin curve."""
    first = x.size // 5
    a = np.vstack([x[first:], np.ones(x.size - first)]).T
    coef, *_ = np.linalg.lstsq(a, y[first:], rcond=None)
    return float(100 * np.max(np.abs(a @ coef - y[first:])) / np.ptp(y[first:]))


def figure_compensated(data: dict, out_png: Path) -> Path:
    """Paper fig. 7: outputs against the compensated references (direct: linear; cross: remaining coupling)."""
    plt = pyplot()
    fig, axs = plt.subplots(2, 2, figsize=(9, 7.5))
    fixed_layout(fig, left=1.1, top=0.65, bottom=0.55, wspace=1.15, hspace=0.8)
    for col, i in enumerate(AXES):
        d = data[i]
        for row, o in enumerate(AXES):
            ax = axs[row, col]
            if i == o:
                # the unit slope as a wide pale band underneath, so the measured curve shows on top of it
                ax.plot(d["ref"], d["ref"], color="0.8", lw=5, solid_capstyle="butt", zorder=1,
                        label="unit slope (ideal)")
                ax.plot(d["ref"], d["y"][o], lw=1.0, color="C0", zorder=3, label="measured, compensated")
                ax.set_title(f"{o} vs {i}_hc: nonlinearity {d['before_pct']:.1f} % -> {d['after_pct']:.2f} %",
                             fontsize=10)
            else:
                ax.plot(d["ref"], d["y"][o], lw=1.0, color="C3", zorder=3, label="measured coupling")
                ax.set_title(f"{o} vs {i}_hc (remaining coupling)", fontsize=10)
            ax.legend(fontsize=8, loc="upper left")
            ax.set_xlabel(f"compensated reference {i}_hc [µm]")
            ax.set_ylabel(f"output {o} [µm]")
            ax.grid(alpha=0.3)
    fig.suptitle("Compensated static characteristics on the device (paper fig. 7)")
    return save_figure(fig, out_png)


def write_demo_report(res, *, device_model=None) -> dict:
    """Figures and ``report.md`` / ``report.html`` for a :class:`~piezo_ident.pipeline.PipelineResult`.

    Inside an :func:`~piezo_ident.io.worker.interpreters` block (the demo's) about half the figures go to its
    interpreters as they become free; outside one, or with none free, all are drawn here (the same files).
    """
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.io.worker import Spread
    from piezo_ident.simulate.plant import Cantilever
    from piezo_ident.report.common import draw_figures
    from piezo_ident.report.experiment import figure_plan_signals
    from piezo_ident.report.hysteresis import plot_fit
    from piezo_ident.report.validation import figure_steps

    out = Path(res.out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    model_plant = Cantilever.from_model(res.model)
    device = Cantilever.from_model(load_model(device_model)) if device_model else model_plant
    device_name = "the simulated device (truth.json)" if device_model else "the identified model"
    sections: list = []
    plan_fit = res.plan_fit

    # about half the figures (the plan's signals, the hysteresis fits, the closed-loop steps), one by one, go to
    # the other interpreters as they become free while this one computes and draws the others
    val = res.validation.get("full on device", res.validation["full"])
    plan = plan_fit.plan
    far = [(figure_plan_signals, (plan, {e.file: plan_fit.recordings[e.file] for e in plan.experiments
                                         if e.axis == ax and e.file in plan_fit.recordings}, ax,
                                  fig_dir / f"experiment_{ax}.png"), {}) for ax in plan.axes]
    far += [(plot_fit, (res.hysteresis_fits[(ax, ax)], fig_dir), {}) for ax in AXES]
    far += [(figure_steps, (val, fig_dir / "fig9_closed_loop_steps.png"), {}),
            (figure_steps, (res.validation["static"], fig_dir / "fig9_static_design.png"),
             {"title": "Closed-loop step responses with the paper's static design C = F/K (cf. paper fig. 9)"})]
    spread = Spread(draw_figures, [(([job],), {}) for job in far], elsewhere=FIGURES_ELSEWHERE)
    try:
        spread.feed()
        comp = _sections(res, sections, fig_dir, model_plant, device if device_model else None, device_name,
                         val, spread)
    except BaseException:
        spread.cancel()
        raise

    sections.append(Section("Beside the paper", "", tables=[_paper_table(res, comp)]))
    from piezo_ident.report.stage import demo_link_section

    sections.append(demo_link_section())     # the demo's second device, on its own page beside this one
    intro = ("Generated by `piezo-ident demo`: `excite` (the default experiment plan), `simulate-plan` (played on "
             "the embedded simulated 2-DOF piezocantilever, `datasets/paper-cantilever/truth.json`: the recordings "
             "are the embedded dataset's), `fit-all`, `synth-imc`, `validate`, `export`. Model: `model.json`; "
             "controller: `controller.json` (without cross terms: `controller_decentralised.json`; static design: "
             "`controller_static.json`); C and MATLAB of `controller.json`: `export/`.")
    md, html = write_report(out, "piezo-ident report: 2-DOF piezocantilever", sections, intro=intro)
    return {"markdown": md, "html": html, "figures": sorted(fig_dir.glob("*.png"))}


def _sections(res, sections: list, fig_dir: Path, model_plant, device, device_name: str, val, spread) -> dict:
    """The report's sections up to the closed loop (:func:`write_demo_report`), appended to ``sections``; the
    figures of the plan's signals, of the hysteresis fits and of the closed loop are ``spread``'s
    (:class:`~piezo_ident.io.worker.Spread`: handed to free interpreters between this one's figures, collected
    at the end).  ``device``: the true device (None: the identified model is the device).  Returns the
    compensated characteristics (:func:`compensated_characteristics`)."""
    from piezo_ident.report.dynamics import plot_step_fit
    from piezo_ident.report.experiment import experiment_section, paper_step_comparison
    from piezo_ident.report.validation import figure_coupling, figure_series

    plan_fit = res.plan_fit
    plan = plan_fit.plan

    # -- the experiment: the plan's signals, the uncertainty it achieved --------------------------------
    static_map = None
    if res.simulated is not None:
        from piezo_ident.simulate.plan import static_map_error

        static_map = {p: static_map_error(plan_fit, res.simulated, p) for p in plan_fit.hysteresis}
    paper = paper_step_comparison(plan_fit, device) if device is not None else None
    device = device if device is not None else model_plant
    experiment = len(sections)
    sections.append(None)

    # -- recordings: fig. 2 and 3 ------------------------------------------------------------------------
    files = _plan_files(plan_fit)
    sweeps = {ax: plan_fit.recordings[e.file] for (kind, ax), e in files.items() if kind == "hysteresis"}
    steps = {ax: plan_fit.recordings[e.file] for (kind, ax), e in files.items() if kind == "steps"}
    f2 = figure_static_characteristics(sweeps, fig_dir / "fig2_static_characteristics.png",
                                       title="Static characteristics: the hysteresis sweep on one input, the other "
                                             "held (paper fig. 2)")
    models = {}
    for i in steps:
        u = {a: steps[i][f"u_{a}"] for a in AXES}
        sim = model_plant.simulate(u)
        for o in AXES:
            models[(i, o)] = sim[o]
    spread.feed()
    f3 = figure_open_loop_steps(steps, fig_dir / "fig3_open_loop_steps.png", models, stimulus="the step train",
                                title="Open-loop step trains, measured and identified model (cf. paper fig. 3)")
    spread.feed()
    sections.append(Section(
        "Recordings and identification",
        "The recorded plan's hysteresis sweeps (each output against the swept input, the other input held at "
        "its operating voltage) and step trains; the cross-axis columns are the coupling. Dashed in the step "
        "figure: the identified model (hysteresis, dynamics and coupling) driven by the same voltages.",
        tables=[_identification_table(res)],
        figures=[(f2, "Static characteristics of the hysteresis sweeps, direct and coupled (paper fig. 2)."),
                 (f3, "Open-loop step trains, measured and identified model (paper fig. 3).")]))

    from piezo_ident.report.creep import creep_figures

    creep = creep_figures(plan_fit, model_plant, fig_dir)
    if creep:
        sections.append(Section(
            "Creep", "The step-hold record (steps in both directions, held 18-30 s) against the model with and "
            "without the creep fitted from it; docs/creep.md says how creep is told from drift.", figures=creep))

    # this interpreter's figures first, the spread ones (some perhaps still to draw here) at the end
    step_fits = []
    for ax in AXES:
        step_fits += [(p, ax) for p in plot_step_fit(res.dynamics_fits[(ax, ax)].fitter, fig_dir, f"dynamics_{ax}")]
        spread.feed()
    comp = compensated_characteristics(res.synthesis["full"].controller, device)
    f7 = figure_compensated(comp, fig_dir / "fig7_compensated.png")
    spread.feed()
    f10 = figure_series(val, fig_dir / "fig10_step_series.png")
    spread.feed()
    f10d = figure_series(val, fig_dir / "fig10b_disturbance.png", name="disturbance")
    spread.feed()
    dec = res.validation.get("decentralised on device", res.validation.get("decentralised"))
    fc = None
    if dec is not None and val.decoupled:
        fc = figure_coupling({"with cross terms (2x2 IMC)": val, "decentralised (no cross terms)": dec},
                             fig_dir / "fig9bc_coupling.png")
    drawn = [value for values in spread.results() for value in values]
    n_plan = len(plan.axes)
    sections[experiment] = experiment_section(plan_fit, fig_dir, static_map=static_map, paper=paper,
                                              drawn=dict(zip(plan.axes, drawn)))

    # -- hysteresis and dynamics fits: fig. 5 and fits ---------------------------------------------------
    figs = []
    for ax, paths in zip(AXES, drawn[n_plan: n_plan + len(AXES)]):
        for p in paths:
            kind = "loops" if p.name.endswith("_loops.png") else "compensated"
            figs.append((p, f"Axis {ax}: PI model vs measurement (paper fig. 5)" if kind == "loops"
                         else f"Axis {ax}: the fitted model with its exact inverse in front (paper fig. 7-a)."))
    figs += [(p, f"Axis {ax}: step fit of D(s) and its residual.") for p, ax in step_fits]
    sections.append(Section("Fits", "", figures=figs))

    # -- compensation: fig. 7 -------------------------------------------------------------------------------
    sections.append(Section(
        "Hysteresis compensation",
        f"Slow sine references through the compensators (the exact inverse of the fitted PI models) into "
        f"{device_name}, open loop. Nonlinearity: the largest distance to the best straight line, in % of the "
        f"output range, for the raw 10 V sine (before) and the compensated reference (after).",
        figures=[(f7, "Compensated characteristics and remaining coupling (paper fig. 7).")]))

    # -- closed loop: fig. 9 and 10 ----------------------------------------------------------------------
    f9, f9s = drawn[n_plan + len(AXES):]
    figs = [(f9, "Closed-loop steps, full design (paper fig. 9)."),
            (f10, "Series of steps on both axes (paper fig. 10)."),
            (f10d, "Step output disturbances, rejected."),
            (f9s, "Closed-loop steps with the paper's static design C = F/K.")]
    if fc is not None:
        figs.insert(1, (fc, "The coupled axis for each step, with and without the cross terms that cancel the "
                            "identified coupling paths (paper fig. 9-b, 9-c)."))
    mimo = ("The controller cancels the identified coupling paths with cross terms (a 2x2 IMC, CONTROLLER.json "
            "version 2); the same design without them (decentralised, the coupling rejected as a disturbance) "
            "is shown for comparison. " if val.decoupled else "")
    sections.append(Section(
        "Closed loop",
        f"The full IMC design (non-minimum-phase zero kept in an all-pass factor, the rest of D inverted) on "
        f"{device_name}, with the six-line loop of docs/realtime-loop.md at 0.2 ms, ±10 V limits, sensor noise and "
        f"quantisation. {mimo}The paper's static design C = F/K is shown for comparison on the identified model: "
        f"its slow poles of D stay in the loop.",
        tables=[_validation_table(res)],
        figures=figs))
    return comp


def _plan_files(fit) -> dict:
    """``{(kind, axis): PlanExperiment}`` of the plan's recorded files."""
    return {(e.kind, e.axis): e for e in fit.plan.experiments if e.file in fit.recordings}


def _identification_table(res) -> tuple[list, list]:
    rows = []
    for (i, o), fit in res.hysteresis_fits.items():
        m = fit.fitter.metrics_
        v = fit.section.get("validation", {})
        d = res.dynamics_fits[(i, o)]
        dyn = d.fitter.dynamics_
        rows.append([f"U_{i} -> {o}" + ("" if i == o else " (coupling)"), fit.fitter.model_.n_operators,
                     f"{m.rms_error_um * 1e3:.0f} nm ({m.rms_error_pct:.2f} %)",
                     f"{v['rms_error_um'] * 1e3:.0f} nm" if "rms_error_um" in v else "–",
                     f"{m.line_rms_error_pct:.2f} %",
                     f"{d.fitter.metrics_.fit_percent:.2f} %",
                     ", ".join(f"{p.real:.0f}" + (f"{p.imag:+.0f}j" if abs(p.imag) > 1e-9 else "")
                               for p in dyn.poles),
                     ", ".join(f"{z.real:.0f}" + (f"{z.imag:+.0f}j" if abs(z.imag) > 1e-9 else "")
                               for z in dyn.zeros) or "–"])
    return (["path", "PI operators", "hysteresis RMS (sweep)", "held-out RMS (check sweep)", "straight line RMS",
             "step fit", "poles [rad/s]", "zeros [rad/s]"], rows)


def _validation_table(res) -> tuple[list, list]:
    rows = []
    for name, val in res.validation.items():
        for ax, s in val.axes.items():
            rows.append([name, ax, f"{s.step_um:.3g} µm", format_ms(s.settling_time_s),
                         format_ms(s.worst_settling_time_s),
                         f"{s.static_error_um * 1e3:+.1f} nm", f"{s.overshoot_pct:.1f} %",
                         f"{s.undershoot_pct:.1f} %", f"{100 * s.coupling_peak_ratio:.2f} %",
                         "–" if s.nominal_coupling_peak_ratio is None else f"{100 * s.nominal_coupling_peak_ratio:.2f} %",
                         "yes" if val.passed else "no"])
    return (["run", "axis", "step", "settling", "worst settling", "static error", "overshoot", "undershoot",
             "coupling peak", "coupling predicted", "spec met"], rows)


def _paper_table(res, comp) -> tuple[list, list]:
    full = res.validation.get("full on device", res.validation["full"])
    static = res.validation["static"]
    dec = res.validation.get("decentralised on device", res.validation.get("decentralised"))
    y, z = full.axes["y"], full.axes["z"]
    rows = [
        ["settling time, y_r = 23 µm (5 % band)", "≈ 20 ms", format_ms(y.settling_time_s),
         format_ms(static.axes["y"].settling_time_s)],
        ["settling time, z_r = 11 µm (5 % band)", "≈ 20 ms", format_ms(z.settling_time_s),
         format_ms(static.axes["z"].settling_time_s)],
        ["static error y / z", "0 (\"the static error is null\")", f"{y.static_error_um * 1e3:+.1f} / {z.static_error_um * 1e3:+.1f} nm",
         f"{static.axes['y'].static_error_um * 1e3:+.1f} / {static.axes['z'].static_error_um * 1e3:+.1f} nm"],
        ["coupling peak on z for the y_r step", "≤ 0.3/23 = 1.3 %", f"{100 * y.coupling_peak_ratio:.2f} %",
         f"{100 * static.axes['y'].coupling_peak_ratio:.2f} %"],
        ["coupling peak on y for the z_r step", "≈ 0.5/11 = 4.5 %", f"{100 * z.coupling_peak_ratio:.2f} %",
         f"{100 * static.axes['z'].coupling_peak_ratio:.2f} %"],
    ]
    if dec is not None and full.decoupled:
        rows += [
            ["coupling peak on z for the y_r step, full design without cross terms", "(no cross terms)",
             f"{100 * dec.axes['y'].coupling_peak_ratio:.2f} %", "–"],
            ["coupling peak on y for the z_r step, full design without cross terms", "(no cross terms)",
             f"{100 * dec.axes['z'].coupling_peak_ratio:.2f} %", "–"],
        ]
    rows += [
        ["hysteresis y before -> after compensation", "clearly reduced (fig. 7)",
         f"{comp['y']['before_pct']:.1f} % -> {comp['y']['after_pct']:.2f} %", "(same compensator)"],
        ["hysteresis z before -> after compensation", "clearly reduced (fig. 7)",
         f"{comp['z']['before_pct']:.1f} % -> {comp['z']['after_pct']:.2f} %", "(same compensator)"],
    ]
    return (["quantity", "paper", "piezo-ident, full design", "paper's static design C = F/K"], rows)
