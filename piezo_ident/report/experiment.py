"""The experiment plan in the report: the signals of each planned file and what the plan achieved.

:func:`figure_plan_signals` draws, per driven input, every planned file's input and the two recorded outputs
(direct and cross); :func:`experiment_section` is the report page of a fitted plan (the signals, the rig
time, and per parameter the uncertainty the plan achieved); :func:`plot_plan_fit` writes the figures of
``fit-all --plot``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piezo_ident.report.common import Section, limit_ticks, pyplot, save_figure

AXES = ("y", "z")
KIND_TITLES = {"steps": "step train", "broadband": "multisine (broadband)", "hysteresis": "hysteresis sweep",
               "hysteresis_check": "held-out sweep"}


def _thin(n: int, max_points: int = 4_000) -> slice:
    return slice(None, None, max(1, n // max_points))


def figure_plan_signals(plan, recordings: dict, axis: str, out_png) -> Path:
    """The files that drive ``axis``: input, direct output and cross output of each, over time.

    Parameters
    ----------
    plan : Plan
    recordings : dict
        ``{file: Recording}`` with ``u_<axis>`` and ``<axis>`` of every axis (missing files are left empty).
    axis : str
        The driven input.
    out_png : path-like

    Returns
    -------
    Path
    """
    plt = pyplot()
    others = [b for b in plan.inputs if b != axis]
    exps = [e for e in plan.experiments if e.axis == axis]
    # a fixed layout: constrained layout measured every tick label of the twelve panels (seconds per figure)
    fig, axs = plt.subplots(3, len(exps), figsize=(3.6 * len(exps), 7.5), squeeze=False)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.07, top=0.87, wspace=0.3, hspace=0.38)
    limit_ticks(fig, 6)           # panels 3.6 inches wide: matplotlib's choice is about ten ticks each
    for col, exp in enumerate(exps):
        rec = recordings.get(exp.file)
        top, mid, bot = axs[0, col], axs[1, col], axs[2, col]
        top.set_title(f"{exp.file}\n{KIND_TITLES.get(exp.kind, exp.kind)}, {exp.duration_s:.1f} s", fontsize=9)
        if rec is None:
            for a in (top, mid, bot):
                a.text(0.5, 0.5, "not recorded", ha="center", va="center", transform=a.transAxes, color="0.5")
            continue
        t = rec.time_s
        sl = _thin(t.size)
        top.plot(t[sl], rec[f"u_{axis}"][sl], lw=0.6, color="k", label=f"U_{axis}")
        for other in others:
            top.plot(t[sl], rec[f"u_{other}"][sl], lw=0.8, color="0.6", label=f"U_{other} (held)")
        mid.plot(t[sl], rec[axis][sl], lw=0.6, color="C0")
        for n, other in enumerate(others):
            bot.plot(t[sl], rec[other][sl], lw=0.6, color=f"C{3 + n}", label=other)
        if not others:
            bot.text(0.5, 0.5, "no other axis", ha="center", va="center", transform=bot.transAxes, color="0.5")
        wiped = exp.details.get("memory_wiped_s")
        if wiped is not None:
            for a in (top, mid, bot):
                a.axvline(wiped, color="C2", lw=0.8, ls="--")
            mid.text(wiped, 0.02, " memory wiped", transform=mid.get_xaxis_transform(), fontsize=7, color="C2")
        if exp.kind == "broadband" and "first_steady_sample" in exp.details:
            d = exp.details
            k0 = d["first_steady_sample"] * plan.sample_time_s
            k1 = (d["first_steady_sample"] + d["steady_periods"] * d["period_samples"]) * plan.sample_time_s
            for a in (top, mid, bot):
                a.axvspan(k0, k1, color="C2", alpha=0.08, lw=0)
        # every panel its own labels with units (the columns have different time scales and ranges)
        first = col == 0
        top.set_ylabel("input [V]", fontsize=10 if first else 8)
        mid.set_ylabel(f"{axis} [µm]" + (" (direct)" if first else ""), fontsize=10 if first else 8)
        bot.set_ylabel(f"{', '.join(others) or 'other'} [µm]" + (" (coupling)" if first else ""),
                       fontsize=10 if first else 8)
        if first:
            top.legend(fontsize=7, loc="upper right")
            if len(others) > 1:
                bot.legend(fontsize=7, loc="upper right")
        for a in (top, mid, bot):
            a.set_xlabel("t [s]", fontsize=10 if a is bot else 8)
            a.grid(alpha=0.3)
            a.tick_params(labelsize=7)
    held = ", ".join(f"U_{b} held at {plan.operating_voltage_v[b]:g} V" for b in others)
    fig.suptitle(f"Experiments on U_{axis}" + (f" ({held})" if held else "") + ": planned input, recorded outputs",
                 fontsize=11)
    return save_figure(fig, out_png)


def plot_plan_fit(fit, out_dir) -> list[Path]:
    """The figures of ``fit-all --plot``: the signals per driven input, every step fit and hysteresis fit.

    Parameters
    ----------
    fit : PlanFit
    out_dir : path-like
        Created if needed.

    Returns
    -------
    list of Path
    """
    from piezo_ident.report.dynamics import plot_step_fit
    from piezo_ident.report.hysteresis import plot_fit

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [figure_plan_signals(fit.plan, fit.recordings, ax, out / f"experiment_{ax}.png") for ax in fit.plan.axes]
    for (i, o), pf in fit.paths.items():
        tag = o if i == o else f"{i}{o}"
        if pf.dynamics is not None:
            paths += plot_step_fit(pf.dynamics.fitter, out, f"dynamics_{tag}")
        if pf.hysteresis is not None:
            paths += plot_fit(pf.hysteresis, out)
    return paths


def uncertainty_rows(fit) -> tuple[list, list]:
    """Per parameter of D(s) and K: the value and the standard deviation the plan achieved (``(header, rows)``)."""
    from piezo_ident.identify.fit_all_text import roots_with_std

    rows = []
    for pf in fit.paths.values():
        if pf.dynamics is None:
            continue
        s = pf.dynamics.section
        for kind in ("poles", "zeros"):
            for value, sr, si in roots_with_std(s, kind):
                if value.imag < 0:
                    continue
                rel = np.hypot(sr, si) / max(abs(value), 1e-300)
                shown = f"{value.real:.5g}" if value.imag == 0 else f"{value.real:.5g} ± {abs(value.imag):.5g}j"
                std = f"{sr:.3g}" if value.imag == 0 else f"{sr:.3g} (re), {si:.3g} (im)"
                rows.append([pf.label, kind[:-1], shown, std, f"{100 * rel:.2g} %"])
        k, ks = s["static_gain"], s.get("static_gain_std", float("nan"))
        rows.append([pf.label, "K", f"{k:.5g} µm/V", f"{ks:.2g}", f"{100 * ks / abs(k):.2g} %"])
        delay = float(s.get("delay_s") or 0.0)
        if delay > 0.0:
            ds = float(s.get("delay_std_s") or float("nan"))
            rows.append([pf.label, "delay", f"{1e3 * delay:.4g} ms", f"{1e3 * ds:.2g} ms", f"{100 * ds / delay:.2g} %"])
    return ["path", "parameter", "value [rad/s]", "std", "relative std"], rows


def experiment_section(fit, fig_dir, *, static_map=None, paper=None, drawn: dict | None = None) -> Section:
    """The report page on the experiment plan.

    Parameters
    ----------
    fit : PlanFit
    fig_dir : path-like
    static_map : dict, optional
        ``{(in, out): {'rms_pct', 'max_pct', ...}}``: the held-out static-map error against the true device
        (known for a simulated device only).
    paper : dict, optional
        ``{axis: {'fast_pole_std_pct', 'slow_pole_std_pct'}}``: the same fit on the paper's single 10 V step.
    drawn : dict, optional
        ``{axis: path}`` of the :func:`figure_plan_signals` figures when they are drawn already (else here).
    """
    drawn = drawn or {}
    figs = [(drawn.get(ax) or figure_plan_signals(fit.plan, fit.recordings, ax, Path(fig_dir) / f"experiment_{ax}.png"),
             f"The experiments on U_{ax}: the planned input (black, the other input held, grey) and the recorded "
             f"outputs, direct (blue) and coupled (red). Dashed: where the sweep has wiped the operators' memory "
             f"(the hysteresis fit and its held-out check start there); shaded: the multisine's steady periods.")
            for ax in fit.plan.axes]
    plan = fit.plan
    files = [[e.file, e.kind.replace("_", " "), f"{e.duration_s:.1f} s", f"{e.n_samples}",
              ", ".join(e.fits) or "–", ", ".join(e.validates) or "–"] for e in plan.experiments]
    tables = [(["file", "kind", "duration", "samples", "fits", "validates"], files), uncertainty_rows(fit)]
    held = []
    for (i, o), pf in fit.paths.items():
        v = pf.hysteresis.section.get("validation") if pf.hysteresis is not None else None
        if v is None:
            continue
        row = [pf.label, v.get("source", "–"), f"{1e3 * v['rms_error_um']:.3g} nm ({v['rms_error_pct']:.3f} %)",
               f"{1e3 * v['max_error_um']:.3g} nm ({v['max_error_pct']:.3f} %)"]
        if static_map is not None and (i, o) in static_map:
            e = static_map[(i, o)]
            row += [f"{1e3 * e['rms_um']:.3g} nm ({e['rms_pct']:.4f} %)", f"{1e3 * e['max_um']:.3g} nm ({e['max_pct']:.3f} %)"]
        held.append(row)
    if held:
        header = ["path", "held-out file", "vs recording, RMS", "vs recording, max"]
        if static_map is not None:
            header += ["static map vs truth, RMS", "static map vs truth, max"]
        tables.append((header, held))
    text = (f"The experiment plan of `piezo-ident excite` (duration {plan.duration}): {len(plan.experiments)} files, "
            f"{plan.total_duration_s:.0f} s of rig time ({plan.total_duration_s / 60:.1f} min) at "
            f"{plan.sample_time_s * 1e3:g} ms, limits " + ", ".join(
                f"U_{ax} {lim[0]:g} to {lim[1]:g} V" for ax, lim in plan.voltage_limits_v.items())
            + ", each input resting at its operating voltage between files. `piezo-ident fit-all` fitted from them: "
            "the dynamics of every path from the step trains, the hysteresis (dynamics accounted for) from the "
            "sweeps, checked on the held-out sweeps; the multisine checks D(s) through the fitted hysteresis. "
            "The tables: what each file is for, the standard deviation of every pole, zero and gain the plan "
            "achieved, and the held-out error of the hysteresis (against the recording, sensor noise included"
            + ("; and the static map against the simulated device's true one" if static_map is not None else "")
            + ").")
    if paper:
        rows = [[ax, f"{v['plan_fast_pct']:.2g} %", f"{v['paper_fast_pct']:.2g} %",
                 f"{v['plan_slow_pct']:.2g} %", f"{v['paper_slow_pct']:.2g} %"] for ax, v in paper.items()]
        tables.append((["axis", "fast pole std, plan", "fast pole std, paper's 10 V step",
                        "slow pole std, plan", "slow pole std, paper's 10 V step"], rows))
        text += (" Last table: the same poles fitted from the paper's own experiment (one 10 V step of 0.2 s per "
                 "axis) on the same device, for comparison.")
    notes = fit.notes
    if notes:
        text += " Notes: " + " ".join(f"{n}." for n in notes)
    return Section("The experiment", text, tables=tables, figures=figs)


def paper_step_comparison(fit, device, seed: int = 0) -> dict:
    """The plan's pole standard deviations against the paper's single 10 V step on the same device.

    The paper's step experiment (:func:`piezo_ident.simulate.dataset.paper_step`) is simulated on ``device``
    and fitted with the orders the plan's fit chose; the relative standard deviations of the fastest and the
    slowest pole of each direct path are compared.

    Returns
    -------
    dict
        ``{axis: {'plan_fast_pct', 'paper_fast_pct', 'plan_slow_pct', 'paper_slow_pct'}}`` for the direct paths
        the plan fitted (axes whose paper step cannot be fitted with those orders are left out).
    """
    import warnings

    from piezo_ident.errors import FitError, InputError, PiezoIdentWarning
    from piezo_ident.identify.dynamics import fit_step_dynamics
    from piezo_ident.simulate.dataset import paper_step

    rng = np.random.default_rng(seed)
    out = {}
    for ax in fit.plan.axes:
        mine = fit.paths[(ax, ax)].dynamics
        if mine is None:
            continue
        cols = paper_step(device, ax, rng)
        o = mine.section["orders"]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", PiezoIdentWarning)
                theirs = fit_step_dynamics((cols[f"u_{ax}"], cols[ax], device.sample_time_s),
                                           n_zeros=o["zeros"], n_poles=o["poles"])
        except (InputError, FitError):
            continue

        def rel(f):
            poles = sorted(f.fitter.poles_std_, key=lambda r: abs(r.value))
            return 100 * poles[-1].relative_std, 100 * poles[0].relative_std

        (pf, ps), (qf, qs) = rel(mine), rel(theirs)
        out[ax] = {"plan_fast_pct": pf, "paper_fast_pct": qf, "plan_slow_pct": ps, "paper_slow_pct": qs}
    return out
