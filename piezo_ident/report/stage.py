"""The report page of the second embedded device, the resonant stage (:mod:`piezo_ident.pipeline_stage`).

Written by :func:`write_stage_report` into the chain's folder (``resonant-stage/`` of the demo's folder;
the committed copy is ``reports/paper-cantilever/resonant-stage/``): the FRF with both fitted models and
the truth (Bode), the broadband fits, the identified mode against the true one, the closed-loop steps on
the true device against the spec, the metrics, the faster specs, and the device beside the paper's
cantilever.  :func:`demo_link_section` is the section of the cantilever's page that points here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from piezo_ident.report.common import Section, format_ms, pyplot, save_figure, write_report

AXES = ("y", "z")
#: how far apart (in combined standard deviations) two fits of one parameter may be and still agree
AGREE_SIGMAS = 3.0


def demo_link_section(stage_dir: str = "resonant-stage") -> Section:
    """The cantilever page's pointer to this device's page (``stage_dir`` relative to the cantilever's page)."""
    from piezo_ident.simulate.stage_dataset import DELAY_SAMPLES, MODES, SAMPLE_TIME_S

    modes = " and ".join(f"{f:g} Hz, ζ {z:g}" for f, z in MODES.values())
    return Section(
        "The second embedded device: a resonant stage",
        f"`piezo-ident demo` also runs the chain on a made-up 2-axis flexure stage (`datasets/resonant-stage/`): "
        f"a lightly damped mode on each axis ({modes}), an input delay of {DELAY_SAMPLES:g} samples at "
        f"{1e-3 / SAMPLE_TIME_S:g} kHz, identified from a broadband (PRBS) record and from a stepped-sine "
        f"frequency response, controlled by the resonant IMC at a settling time of a few ms and validated on "
        f"the true device. Its page: [{stage_dir}/report.html]({stage_dir}/report.html) (Markdown: "
        f"[{stage_dir}/report.md]({stage_dir}/report.md)).")


def _sampled(dyn, gain: float, ts: float, f_hz: np.ndarray) -> np.ndarray:
    """``gain`` times the ZOH-sampled response of ``dyn`` with its delay (sensor convention) at ``f_hz``."""
    from piezo_ident.control.discrete import DiscreteTF

    return gain * DiscreteTF.normalised(*dyn.sensor_tf(ts)).freqresp(2 * np.pi * np.asarray(f_hz), ts)


def _truth_paths(files: dict) -> dict:
    """``{axis: (Dynamics with delay, small-signal gain w_0 in µm/V)}`` of the true device."""
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.simulate.plant import Cantilever

    plant = Cantilever.from_model(load_model(files["truth"]))
    return {ax: (plant.direct(ax).dynamics, float(plant.direct(ax).hysteresis.weights[0])) for ax in AXES}


def figure_bode(res, files: dict, truth: dict, out_png: Path) -> Path:
    """Both axes' measured FRF with the FRF fit, the broadband fit and the truth; their relative errors below.

    The models are drawn as the sampled rig responds (ZOH, sensor read before the new input, the delay
    included), which is what the analyser measured.  The truth's relative error is the measurement noise
    itself: a fit whose error lies on it describes the data to the noise.
    """
    plt = pyplot()
    fig, axs = plt.subplots(3, 2, figsize=(12, 9), sharex="col", gridspec_kw={"height_ratios": [3, 2, 1.6]})
    for col, ax in enumerate(AXES):
        frf = res.dynamics_fits[("frf", ax)].data[0]
        f, h = np.asarray(frf.frequency_hz), np.asarray(frf.response_um_per_v)
        fine = np.geomspace(f[0], f[-1], 400)
        curves = {}
        for kind, style in (("frf", ("C1", "-", "FRF fit")), ("broadband", ("C0", "--", "broadband fit"))):
            est = res.dynamics_fits[(kind, ax)].estimate
            curves[kind] = (_sampled(est.delayed_dynamics, est.static_gain, est.sample_time_s, fine),
                            _sampled(est.delayed_dynamics, est.static_gain, est.sample_time_s, f), style)
        ts = res.dynamics_fits[("frf", ax)].estimate.sample_time_s
        dyn, w0 = truth[ax]
        curves["truth"] = (_sampled(dyn, w0, ts, fine), _sampled(dyn, w0, ts, f), ("k", ":", "truth (w_0 D)"))
        ph_h = np.degrees(np.unwrap(np.angle(h)))
        a1, a2, a3 = axs[:, col]
        a1.loglog(f, np.abs(h), "o", ms=2.5, color="0.55", label=f"measured ({Path(frf.source).name})")
        for kind in ("truth", "frf", "broadband"):
            g_fine, g, (c, ls, lab) = curves[kind]
            ph = np.degrees(np.unwrap(np.angle(g_fine)))
            ph += 360.0 * np.round((ph_h[0] - np.interp(f[0], fine, ph)) / 360.0)
            a1.loglog(fine, np.abs(g_fine), ls, color=c, lw=1.0, label=lab)
            a2.semilogx(fine, ph, ls, color=c, lw=1.0)
            err = np.maximum(np.abs(g / h - 1.0), 1e-7)
            a3.loglog(f, err, ls, color=c, lw=0.9,
                      label=("measurement noise (truth vs measured)" if kind == "truth" else lab))
        a2.semilogx(f, ph_h, "o", ms=2.5, color="0.55")
        modes = ", ".join(f"{kind}: {_mode_short(res.dynamics_fits[(kind, ax)].estimate)}" for kind in ("frf", "broadband"))
        a1.set_title(f"axis {ax}: {modes}", fontsize=9)
        a1.set_ylabel("|G| [µm/V]")
        a2.set_ylabel("phase [deg]")
        a3.set_ylabel("|G/H - 1| [1]")
        a3.set_xlabel("frequency [Hz]")
        for a in (a1, a2, a3):
            a.grid(alpha=0.3)            # major lines only: the minor ones of six log axes double the drawing time
        a1.legend(loc="lower left", fontsize=8)
        a3.legend(loc="upper left", fontsize=7)
    fig.suptitle("Resonant stage: measured frequency responses, the two fitted models and the truth")
    # fixed margins: a layout engine measures the figure by drawing it once more (as long as the save itself)
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.06, top=0.925, hspace=0.08, wspace=0.18)
    return save_figure(fig, out_png)


def _mode_short(est) -> str:
    from piezo_ident.simulate.stage_dataset import main_mode

    m = main_mode(est)
    return "no mode" if m is None else f"{m['frequency_hz']:.1f} Hz ζ {m['damping']:.4f}"


def write_stage_report(res, files: dict) -> dict:
    """Figures and ``report.md`` / ``report.html`` of a :class:`~piezo_ident.pipeline_stage.StageResult`.

    Returns
    -------
    dict
        ``{'markdown': Path, 'html': Path, 'figures': [Path, ...]}``.
    """
    from piezo_ident.report.dynamics import plot_broadband_fit
    from piezo_ident.report.validation import figure_steps

    out = Path(res.out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    truth = _truth_paths(files)
    spec = res.settling_time_s
    sections = [Section("The device and its recordings", _device_text(), tables=[_device_table(truth, files)])]

    bode = figure_bode(res, files, truth, fig_dir / "stage_bode.png")
    figs = [(bode, "The stepped-sine FRF of each axis (points) with the model fitted to it (FRF fit), the model "
                   "fitted to the broadband record (dashed) and the truth (dotted), as the sampled rig responds; "
                   "below, the relative complex error of each against the measurement: the truth's is the "
                   "measurement noise.")]
    for ax in AXES:
        fit = res.dynamics_fits[("broadband", ax)]
        for p in plot_broadband_fit(fit.estimate, fit.data[0], fig_dir, stem=f"stage_{ax}"):
            figs.append((p, f"Axis {ax}: the broadband (PRBS) record against the model fitted to it, a zoom with the "
                            "residual, and the spectra of the output and of the residual."))
    sections.append(Section(
        "Dynamics from the FRF and from the broadband record",
        "`fit-dynamics` with default options on each file (the kind and the orders chosen from the data: the "
        "FRF by its columns, the PRBS as a broadband record). The identified mode, delay and gain against the "
        "truth, each fit with its own standard deviation; the last table says whether the two fits agree "
        f"within their uncertainties (difference over the combined standard deviation, agreeing up to "
        f"{AGREE_SIGMAS:g}).",
        tables=[_identification_table(res, truth), _agreement_table(res)], figures=figs))

    sections.append(Section(
        "Hysteresis",
        "`fit-hysteresis` on the 1 Hz, 10 V sine of each axis with the broadband D(s) accounted for (its delay "
        "included: the hysteresis finds none of its own), checked on the held-out 5 V sine. The FRF model "
        "(`model_frf.json`) carries the same hysteresis.",
        tables=[_hysteresis_table(res)]))

    val = res.validation["broadband"]
    f9 = figure_steps(val, fig_dir / "stage_closed_loop_steps.png",
                      title=f"Resonant stage: closed-loop steps on the true device, {spec * 1e3:g} ms spec "
                            "(model from the broadband records)")
    sections.append(Section(
        f"Closed loop at {spec * 1e3:g} ms on the true device",
        f"`synth-imc --settling-time {spec:g}` on each model: the resonant IMC decides per mode whether to cancel "
        "it (invert it in Q), notch it or keep it in the loop, checking the loop with each mode moved over its "
        "uncertainty (at least 3 % in frequency and 10 % in damping). `validate` then runs each controller on the "
        f"true device (`truth.json`: hysteresis, dynamics, delay, the unmodelled coupling, sensor noise) with "
        f"steps of {', '.join(f'{v:g} µm on {k}' for k, v in _steps(val).items())}, a series of steps on both "
        "axes and output disturbances; the spec is met when every step settles within 10 % of it.",
        tables=[_design_table(res), _validation_table(res)],
        figures=[(f9, "Closed-loop steps on the true device with the controller of the broadband model: the "
                      "direct axis in its 5 % band against the spec, and the coupled axis.")]))

    sections.append(Section(
        "Faster specs",
        "The same design on the broadband model at faster specs: which treatment each mode gets, whether the "
        "design is robust, and the largest step that stays within the ±10 V limits (the full range is the "
        f"step from 0 to 10 V). {spec * 1e3:g} ms is the fastest of 1-2-5 ms at which a full-range step of both "
        "axes stays within the limits.",
        tables=[_survey_table(res)]))
    sections.append(Section("Beside the paper's cantilever", "", tables=[_beside_table(res, truth)]))
    intro = ("Generated by `piezo-ident demo` (after the paper cantilever's chain) with "
             "`piezo_ident.pipeline_stage.run_resonant_stage` on `datasets/resonant-stage/` (a made-up 2-axis "
             "flexure stage; its README says how the data were made). Models: `model.json` (broadband) and "
             "`model_frf.json` (FRF); controllers: `controller.json` and `controller_frf.json`; C and MATLAB of "
             "`controller.json`: `export/`. By hand:\n\n"
             "- `fit-dynamics broadband_y.csv.gz --axis y -o model.json` (and z)\n"
             "- `fit-dynamics frf_y.csv --axis y --sample-time 1e-4 -o model_frf.json` (and z)\n"
             "- `fit-hysteresis sine_y_10V.csv.gz --axis y -o model.json --validate sine_y_5V.csv.gz` (and z)\n"
             f"- `synth-imc model.json --settling-time {spec:g} -o controller.json`\n"
             "- `validate controller.json --model truth.json` (its steps: the paper's 23 and 11 µm capped at 80 % "
             "of each range; the page's are 8 µm)\n"
             "- `export controller.json --format c -o export/` (and `--format matlab`)")
    md, html_path = write_report(out, "piezo-ident report: a resonant flexure stage", sections,
                                 intro=intro)
    return {"markdown": md, "html": html_path, "figures": sorted(fig_dir.glob("*.png"))}


def _steps(val) -> dict:
    return {ax: abs(s.step_um) for ax, s in val.axes.items()}


def _device_text() -> str:
    return ("Made up, simulated by the project's plant (`piezo_ident.simulate.stage_dataset.resonant_stage`): per "
            "axis a Prandtl-Ishlinskii hysteresis, then D(s) with a lightly damped flexure mode (and on y the "
            "amplifier's first-order lag), an input delay, a small coupling through the other axis's flexure, a "
            "capacitive sensor with noise and quantisation, ±10 V amplifiers, 10 kHz. The broadband records and "
            "the FRFs stay within ±0.5 V of rest, below every PI operator but the first: they see the small-signal "
            "gain w_0 of the hysteresis times D(s).")


def _device_table(truth: dict, files: dict) -> tuple[list, list]:
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.simulate.plant import Cantilever

    doc = load_model(files["truth"])
    plant = Cantilever.from_model(doc)
    rows = []
    for ax in AXES:
        dyn, w0 = truth[ax]
        rows.append([ax, _modes_text(dyn), _real_poles_text(dyn), f"{dyn.delay_s * 1e3:.3g} ms "
                     f"({dyn.delay_s / plant.sample_time_s:.3g} samples)", f"{w0:.3g} µm/V",
                     f"{float(plant.direct(ax).hysteresis.output(np.array([0.0, 10.0]))[-1]):.3g} µm",
                     f"{plant.noise_std_um[ax] * 1e3:.3g} nm"])
    return (["axis", "mode(s)", "real poles", "input delay", "small-signal gain w_0", "output at 10 V",
             "sensor noise"], rows)


def _modes_text(dyn) -> str:
    p = dyn.poles[dyn.poles.imag > 0]
    return ", ".join(f"{abs(q) / (2 * math.pi):.4g} Hz, ζ {-q.real / abs(q):.3g}" for q in p) or "none"


def _real_poles_text(dyn) -> str:
    p = dyn.poles[dyn.poles.imag == 0]
    return ", ".join(f"{-q.real / (2 * math.pi):.4g} Hz" for q in p) or "none"


def _pm(x: float, sd: float, fmt: str) -> str:
    return f"{x:{fmt}} ± {sd:.2g}"


def _identification_table(res, truth: dict) -> tuple[list, list]:
    from piezo_ident.simulate.stage_dataset import identification_errors, main_mode

    errs = identification_errors(res.dynamics_fits)
    rows = []
    for ax in AXES:
        dyn, w0 = truth[ax]
        p = dyn.poles[dyn.poles.imag > 0][0]
        ts = res.dynamics_fits[("broadband", ax)].estimate.sample_time_s
        f0, z0 = abs(p) / (2 * math.pi), -p.real / abs(p)
        for kind in ("broadband", "frf"):
            est, e = res.dynamics_fits[(kind, ax)].estimate, errs[ax][kind]
            m = main_mode(est)
            rows.append([ax, kind, f"{est.orders['zeros']}/{est.orders['poles']}",
                         f"{_pm(m['frequency_hz'], m['frequency_std_hz'], '.3f')} Hz",
                         f"{100 * e['frequency_error']:+.2g} % ({e['frequency_sigmas']:+.1f} σ)",
                         _pm(m["damping"], m["damping_std"], ".5f"),
                         f"{100 * e['damping_error']:+.2g} % ({e['damping_sigmas']:+.1f} σ)",
                         _pm(est.delay_s / ts, est.delay_std_s / ts, ".4f"),
                         f"{e['delay_error_samples']:+.2g} ({e['delay_sigmas']:+.1f} σ)",
                         f"{_pm(est.static_gain, est.static_gain_std, '.5f')} µm/V"])
        rows.append([ax, "**truth**", "0/" + str(dyn.poles.size), f"{f0:.3f} Hz", "", f"{z0:.5f}", "",
                     f"{dyn.delay_s / ts:.4f}", "", f"{w0:.5f} µm/V"])
    return (["axis", "from", "zeros/poles", "mode frequency", "error", "mode damping", "error",
             "delay [samples]", "error [samples]", "K"], rows)


def _agreement_table(res) -> tuple[list, list]:
    from piezo_ident.simulate.stage_dataset import main_mode

    rows = []
    for ax in AXES:
        b, f = res.dynamics_fits[("broadband", ax)].estimate, res.dynamics_fits[("frf", ax)].estimate
        mb, mf = main_mode(b), main_mode(f)
        ts = b.sample_time_s
        for name, xb, sb, xf, sf, unit in (
                ("mode frequency", mb["frequency_hz"], mb["frequency_std_hz"], mf["frequency_hz"],
                 mf["frequency_std_hz"], "Hz"),
                ("mode damping", mb["damping"], mb["damping_std"], mf["damping"], mf["damping_std"], ""),
                ("delay", b.delay_s / ts, b.delay_std_s / ts, f.delay_s / ts, f.delay_std_s / ts, "samples"),
                ("K", b.static_gain, b.static_gain_std, f.static_gain, f.static_gain_std, "µm/V")):
            z = (xf - xb) / math.hypot(sb, sf)
            rows.append([ax, name, f"{xf - xb:+.3g} {unit}".strip(), f"{math.hypot(sb, sf):.2g} {unit}".strip(),
                         f"{z:+.1f}", "yes" if abs(z) <= AGREE_SIGMAS else "no"])
    return (["axis", "parameter", "FRF - broadband", "combined σ", "in σ", "agree"], rows)


def _hysteresis_table(res) -> tuple[list, list]:
    rows = []
    for ax, fit in res.hysteresis_fits.items():
        m, v = fit.fitter.metrics_, fit.section.get("validation", {})
        rows.append([ax, fit.fitter.model_.n_operators, f"{m.rms_error_um * 1e3:.2f} nm ({m.rms_error_pct:.3f} %)",
                     f"{v['rms_error_um'] * 1e3:.2f} nm" if "rms_error_um" in v else "–",
                     f"{m.line_rms_error_pct:.2f} %", fit.section.get("delay_samples", 0)])
    return (["axis", "PI operators", "RMS (10 V sine)", "held-out RMS (5 V sine)", "straight line RMS",
             "delay of its own [samples]"], rows)


def _design_table(res) -> tuple[list, list]:
    rows = []
    for kind in ("broadband", "frf"):
        for ax, des in res.synthesis[kind].designs.items():
            r = des.resonance
            for d in (r.modes if r is not None else ()):
                rows.append([kind, ax, f"{d.mode.frequency_hz:.1f} Hz, ζ {d.mode.damping:.4f}",
                             f"{100 * d.mode.frequency_error:.1f} %", d.treatment, d.why,
                             format_ms(r.check.worst_settling_time_s), f"{100 * r.check.worst_overshoot:.2f} %",
                             f"{des.voltage.max_step_um:.3g} of {des.voltage.step_um:.3g} µm"])
    return (["model", "axis", "mode", "checked off by", "treatment", "why", "worst perturbed settling",
             "worst overshoot", "largest step within ±10 V"], rows)


def _validation_table(res) -> tuple[list, list]:
    rows = []
    for kind, val in res.validation.items():
        for ax, s in val.axes.items():
            rows.append([f"{kind} model", ax, f"{s.step_um:.3g} µm", format_ms(s.settling_time_s),
                         format_ms(s.worst_settling_time_s), f"{s.overshoot_pct:.2f} %",
                         f"{s.static_error_um * 1e3:+.2f} nm", f"{s.worst_static_error_um * 1e3:+.2f} nm",
                         format_ms(s.disturbance_settling_time_s), f"{100 * s.coupling_peak_ratio:.2f} %",
                         "yes" if val.passed else "no"])
    return (["controller from", "axis", "step", "settling", "worst settling", "overshoot", "static error",
             "worst static error", "disturbance rejected in", "coupling peak", "spec met"], rows)


def _survey_table(res) -> tuple[list, list]:
    rows = []
    for r in res.survey:
        rows.append([f"{r['spec_s'] * 1e3:g} ms", r["axis"], ", ".join(r["treatments"]) or "–",
                     "yes" if r["robust"] else "no", format_ms(r["worst_settling_s"]),
                     f"{100 * r['worst_overshoot']:.2f} %",
                     f"{r['max_step_um']:.3g} µm ({100 * r['max_step_um'] / r['full_range_um']:.0f} %)",
                     "–" if r["suggested_s"] is None else f"{r['suggested_s'] * 1e3:.3g} ms"])
    return (["spec", "axis", "mode treatment", "robust", "worst perturbed settling", "worst overshoot",
             "largest step within ±10 V (of the range)", "a robust design reaches"], rows)


def _beside_table(res, truth: dict) -> tuple[list, list]:
    from piezo_ident.simulate.plant import paper_cantilever

    cant = paper_cantilever()
    val = res.validation["broadband"]
    ts = res.dynamics_fits[("broadband", "y")].estimate.sample_time_s

    def poles(dyn):
        return ", ".join(f"{-p.real:.0f}" for p in dyn.poles)

    rows = [
        ["device", "2-DOF piezocantilever (paper's)", "2-axis flexure stage (made up)"],
        ["sample time", f"{cant.sample_time_s * 1e3:g} ms", f"{ts * 1e3:g} ms"],
        ["D(s) of y / z", f"real poles {poles(cant.direct('y').dynamics)} / {poles(cant.direct('z').dynamics)} "
                          "rad/s, a non-minimum-phase zero on y", f"{_modes_text(truth['y'][0])} and a "
                          f"{_real_poles_text(truth['y'][0])} pole / {_modes_text(truth['z'][0])}"],
        ["input delay", "none", f"{truth['y'][0].delay_s / ts:.3g} samples"],
        ["dynamics identified from", "step recordings (the step fit)", "a ±0.5 V PRBS record and a stepped-sine FRF per axis"],
        ["hysteresis identified from", "slow full-range sweeps", "1 Hz sines, 10 V (5 V held out)"],
        ["spec (5 % band)", "20 ms (the paper's)", f"{res.settling_time_s * 1e3:g} ms"],
        ["design", "cancel D's poles, keep the NMP zero (all-pass)", "resonant IMC: "
         + "; ".join(f"{ax} " + ", ".join(d.treatment for d in des.resonance.modes)
                     for ax, des in res.synthesis["broadband"].designs.items() if des.resonance is not None)],
        ["settling on the true device y / z", "see the cantilever page",
         " / ".join(format_ms(val.axes[ax].settling_time_s) for ax in AXES)],
    ]
    return (["", "paper cantilever", "resonant stage"], rows)
