"""Figures of the closed-loop validation (like paper fig. 9 and 10) and ``validation.md``.

matplotlib (Agg backend) is imported inside the functions only.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from piezo_ident.errors import InputError
from piezo_ident.io.files import write_bytes_atomic
from piezo_ident.report.common import fixed_layout, pyplot, save_figure



def _axes(result) -> tuple:
    return tuple(result.axes)


def _letter(axes, step_ax: str, out_ax: str) -> str:
    """The panel letter, row by row (the paper's fig. 9: a, b over c, d)."""
    n = len(axes)
    k = axes.index(out_ax) * n + axes.index(step_ax)
    return chr(ord("a") + k) if k < 26 else str(k + 1)


def figure_steps(result, out_png, title: str = "Closed-loop step responses (cf. paper fig. 9)") -> Path:
    """Paper fig. 9: the single-axis steps, direct and coupled axes (``title`` on top).

    Columns: the step of each axis's reference; rows: each axis's deflection (any number of axes).
    Solid: the true deflection; light: the sensor samples; dashed: the reference;
    shaded: the settling band around the reference after the step; dotted
    vertical lines: the spec and spec + tolerance.
    """
    plt = pyplot()
    axes = _axes(result)
    n = len(axes)
    size = (10, 7) if n == 2 else (5 * n, 3.5 * n)
    fig, axs = plt.subplots(n, n, figsize=size, squeeze=False)
    fixed_layout(fig, left=1.1, top=0.65, bottom=0.55, wspace=1.15, hspace=0.8)
    spec, band, tol = result.settling_time_s, result.settling_band, result.tolerance
    for col, step_ax in enumerate(axes):
        exp = result.experiments[f"step_{step_ax}"]
        res, ev = exp.result, exp.events[0]
        t_ms = (res.t - res.t[ev.start]) * 1e3
        met = result.metrics[f"step_{step_ax}"][0]
        for row, out_ax in enumerate(axes):
            ax = axs[row, col]
            ax.plot(t_ms, res.m[out_ax], color="0.75", lw=0.6, label="sensor")
            ax.plot(t_ms, res.y_true[out_ax], color="C0", lw=1.3, label="deflection")
            ax.plot(t_ms, res.r[out_ax], "k--", lw=1.0, label="reference")
            if out_ax == step_ax:
                level = float(res.r[out_ax][-1])
                half = band * abs(ev.size_um)
                after = t_ms >= 0
                ax.fill_between(t_ms[after], level - half, level + half, color="C2", alpha=0.15, lw=0,
                                label=f"±{band:.0%} band")
                for x, ls, lab in ((spec * 1e3, ":", "spec"), (spec * (1 + tol) * 1e3, "-.", f"spec + {tol:.0%}")):
                    ax.axvline(x, color="C3", ls=ls, lw=0.9, label=lab)
                ts = met.settling_time_s
                txt = ("settles in " + (f"{ts * 1e3:.1f} ms" if math.isfinite(ts) else "never")
                       + f" (spec {spec * 1e3:.3g} ms)\nstatic error {met.static_error_um:+.3f} µm")
                ax.set_title(f"({_letter(axes, step_ax, out_ax)}) {out_ax} for a {ev.size_um:.3g} µm {step_ax}_r step")
            else:
                c = met.coupling.get(out_ax, {})
                peak, static = c.get("peak_um", math.nan), c.get("static_um", math.nan)
                txt = (f"coupling peak {peak:.3f} µm = {c.get('peak_ratio', math.nan):.2%} of the step\n"
                       f"static coupling {static:+.3f} µm")
                ax.set_title(f"({_letter(axes, step_ax, out_ax)}) {out_ax} (coupled) for the {step_ax}_r step")
            ax.text(0.98, 0.04, txt, transform=ax.transAxes, ha="right", va="bottom", fontsize=8,
                    bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.8"})
            ax.set_xlabel("time from the step (ms)")
            ax.set_ylabel(f"{out_ax} (µm)")
            ax.grid(alpha=0.3)
            if row == 0 and col == 0:
                ax.legend(loc="center right", fontsize=8)
    fig.suptitle(title)
    return save_figure(fig, out_png)


def figure_coupling(results: dict, out_png) -> Path:
    """Paper fig. 9-b and 9-c for several controllers: the other axis's response to each single-axis step.

    Parameters
    ----------
    results : dict
        ``{label: ValidationResult}``, e.g. ``{"with cross terms": ..., "decentralised": ...}``, validated on the
        same plant with the same steps.
    out_png : path-like

    Returns
    -------
    Path

    Left: z (coupled) for the y_r step; right: y for the z_r step; the true deflection (noise-free) of each
    controller minus the reference, in µm, with its peak in % of the step in the legend.
    """
    plt = pyplot()
    axes = _axes(next(iter(results.values())))
    pairs = [(s, o) for s in axes for o in axes if o != s]
    cols = min(len(pairs), 2 if len(axes) == 2 else len(axes))
    rows = max(1, math.ceil(len(pairs) / max(cols, 1)))
    fig, axs = plt.subplots(rows, max(cols, 1), figsize=(5.5 * max(cols, 1), 4.2 * rows), squeeze=False)
    fixed_layout(fig, left=1.1, top=0.65, bottom=0.55, wspace=1.15, hspace=0.8)
    for k, (step_ax, out_ax) in enumerate(pairs):
        ax = axs[k // cols, k % cols]
        size = None
        for i, (label, result) in enumerate(results.items()):
            exp = result.experiments[f"step_{step_ax}"]
            res, ev = exp.result, exp.events[0]
            c = result.metrics[f"step_{step_ax}"][0].coupling.get(out_ax, {})
            size = ev.size_um
            t_ms = (res.t - res.t[ev.start]) * 1e3
            dev = res.y_true[out_ax] - res.r[out_ax]
            ax.plot(t_ms, dev * 1e3, lw=1.3, color=f"C{i}",
                    label=f"{label}: peak {c.get('peak_um', math.nan) * 1e3:.0f} nm = "
                          f"{c.get('peak_ratio', math.nan):.2%}")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_title(f"({_letter(axes, step_ax, out_ax)}) {out_ax} (coupled) for a {size:.3g} µm {step_ax}_r step")
        ax.set_xlabel("time from the step (ms)")
        ax.set_ylabel(f"{out_ax} - {out_ax}_r (nm)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle("Coupling with and without cross terms (cf. paper fig. 9-b, 9-c; noise-free deflection)")
    return save_figure(fig, out_png)


def figure_series(result, out_png, name: str = "series", title: str | None = None) -> Path:
    """Paper fig. 10 (or the disturbance run): every axis over the whole experiment, and the voltages."""
    plt = pyplot()
    exp = result.experiments[name]
    res = exp.result
    axes = _axes(result)
    n = len(axes)
    fig, axs = plt.subplots(n + 1, 1, figsize=(10, 8 if n == 2 else 2.7 * n + 2.6), sharex=True,
                            gridspec_kw={"height_ratios": [3] * n + [2]})
    fixed_layout(fig, left=1.1, top=0.45, bottom=0.55, hspace=0.6)
    for row, out_ax in enumerate(axes):
        ax = axs[row]
        ax.plot(res.t, res.m[out_ax], color="0.75", lw=0.6, label="sensor")
        ax.plot(res.t, res.y_true[out_ax], color="C0", lw=1.2, label="deflection")
        ax.plot(res.t, res.r[out_ax], "k--", lw=1.0, label="reference")
        if np.any(res.d[out_ax] != 0):
            ax.plot(res.t, res.d[out_ax], color="C1", lw=0.9, label="output disturbance")
        for ev in exp.events:
            if ev.axis == out_ax:
                ax.axvspan(res.t[ev.start], res.t[ev.start] + result.settling_time_s, color="C3", alpha=0.08)
        ax.set_ylabel(f"{out_ax} (µm)")
        ax.set_xlabel("time (s)")
        ax.tick_params(labelbottom=True)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    for out_ax in axes:
        axs[n].plot(res.t, res.u[out_ax], lw=1.0, label=f"U_{out_ax}")
    axs[n].set_ylabel("voltage (V)")
    axs[n].set_xlabel("time (s)")
    axs[n].grid(alpha=0.3)
    axs[n].legend(loc="upper right", fontsize=8)
    fig.suptitle(title or exp.title + " (shaded: the settling-time spec after each step)")
    return save_figure(fig, out_png)


def figure_tracking(result, name: str, out_png) -> Path:
    """A reference or scan run: reference and deflection of each axis it moves, and the tracking error."""
    plt = pyplot()
    exp = result.experiments[name]
    res = exp.result
    moved = [m.axis for m in result.tracking.get(name, [])]
    fig, axs = plt.subplots(2, len(moved), figsize=(6 * len(moved), 6), sharex=True, squeeze=False)
    fixed_layout(fig, left=1.1, top=0.65, bottom=0.55, wspace=1.15, hspace=0.6)
    for col, ax_name in enumerate(moved):
        m = next(x for x in result.tracking[name] if x.axis == ax_name)
        top, bottom = axs[0, col], axs[1, col]
        top.plot(res.t, res.r[ax_name], "k--", lw=1.0, label="reference")
        top.plot(res.t, res.y_true[ax_name], color="C0", lw=1.2, label="deflection")
        top.set_ylabel(f"{ax_name} (µm)")
        top.set_title(f"{exp.title}")
        top.grid(alpha=0.3)
        top.legend(loc="upper right", fontsize=8)
        bottom.plot(res.t, (res.y_true[ax_name] - res.r[ax_name]) * 1e3, color="C3", lw=1.0)
        txt = f"RMS {m.rms_error_um:.3g} µm = {m.rms_error_of_range:.2%} of the range, max {m.max_error_um:.3g} µm"
        if m.amplitude_ratio is not None:
            txt += f"\n{m.frequency_hz:.4g} Hz: amplitude ratio {m.amplitude_ratio:.4f}, lag {m.phase_lag_deg:.2f}°"
        off = [x for x in result.tracking_without_compensator.get(name, []) if x.axis == ax_name]
        if off:
            txt += f"\nwithout the compensator: RMS {off[0].rms_error_of_range:.2%} of the range"
        pre = [x for x in result.tracking_prefiltered.get(name, []) if x.axis == ax_name]
        if pre:
            txt += f"\nthe scan prefiltered (lag inverted): RMS {pre[0].rms_error_of_range:.2%} of the range"
        bottom.text(0.02, 0.04, txt, transform=bottom.transAxes, fontsize=8, va="bottom",
                    bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.8"})
        bottom.set_ylabel(f"{ax_name} - {ax_name}_r (nm)")
        bottom.set_xlabel("time (s)")
        bottom.grid(alpha=0.3)
    fig.suptitle(f"Tracking: {name} (true deflection)")
    return save_figure(fig, out_png)


def _fmt_ms(x) -> str:
    return "never" if x is None or not math.isfinite(x) else f"{x * 1e3:.1f}"


def _fmt_ratio(x) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x:.2%}"


def _decentralised(result, ax: str):
    """The nominal coupling synth-imc predicted for the decentralised design (None when not recorded)."""
    rec = getattr(result, "coupling_record", None) or {}
    peaks = rec.get("nominal_peak_decentralised") if isinstance(rec, dict) else None
    return peaks.get(ax) if isinstance(peaks, dict) else None


def _md_table(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _limits_text(plant, axes) -> str:
    """``-10 to 10 V`` when every axis has the same amplifier, else ``x -10 to 10 V, z 0 to 100 V``."""
    lims = {ax: plant.limits(ax) for ax in axes}
    if len(set(lims.values())) == 1:
        lo, hi = next(iter(lims.values()))
        return f"{lo:g} to {hi:g} V"
    return ", ".join(f"{ax} {lo:g} to {hi:g} V" for ax, (lo, hi) in lims.items())


def write_validation_report(result, out_dir, *, controller_path: str = "", model_path: str = "") -> dict:
    """Write ``steps.png``, ``series.png``, ``disturbance.png`` and ``validation.md`` into ``out_dir``.

    Parameters
    ----------
    result : ValidationResult
    out_dir : path-like
        Created when absent.
    controller_path, model_path : str
        Named in the page.

    Returns
    -------
    dict
        ``{'markdown': Path, 'figures': [Path, ...]}``.

    Raises
    ------
    InputError
        When the directory cannot be created or a file cannot be written (no partial file is left).
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the report directory {out}: {exc.strerror or exc}") from None
    figs = [figure_steps(result, out / "steps.png"), figure_series(result, out / "series.png"),
            figure_series(result, out / "disturbance.png", name="disturbance",
                          title="Step output disturbances (shaded: the settling-time spec after each)")]
    tracked = [name for name in result.tracking]
    figs += [figure_tracking(result, name, out / f"{name}.png") for name in tracked]
    spec_ms = result.settling_time_s * 1e3
    verdict = "**passed**" if result.passed else "**missed the spec**"
    rows = []
    for ax, s in result.axes.items():
        rows.append([ax, f"{s.step_um:.3g}", _fmt_ms(s.settling_time_s), f"{spec_ms:.3g}",
                     _fmt_ms(s.worst_settling_time_s), f"{s.static_error_um:+.4f}", f"{s.overshoot_pct:.2f}",
                     f"{s.undershoot_pct:.2f}", f"{s.coupling_peak_ratio:.2%}", _fmt_ratio(s.nominal_coupling_peak_ratio),
                     _fmt_ratio(_decentralised(result, ax)), f"{s.static_coupling_um:+.4f}",
                     _fmt_ms(s.disturbance_settling_time_s)])
    header = ["axis", "step (µm)", "settling (ms)", "spec (ms)", "worst settling (ms)", "static error (µm)",
              "overshoot (%)", "undershoot (%)", "coupling peak (other axis / this step)",
              "nominal coupling predicted (this controller)", "nominal coupling without cross terms",
              "static coupling on the other axis (µm)",
              "disturbance rejected (ms)"]
    step_rows = []
    for name, ms in result.metrics.items():
        for m in ms:
            step_rows.append([name, m.axis, m.kind, f"{m.step_time_s * 1e3:.1f}", f"{m.size_um:+.3g}",
                              _fmt_ms(m.settling_time_s), f"{m.static_error_um:+.4f}",
                              "" if not math.isfinite(m.overshoot_pct) else f"{m.overshoot_pct:.2f}",
                              "" if not math.isfinite(m.coupling_peak_ratio) else f"{m.coupling_peak_ratio:.2%}"])
    p = result.plant
    coupling = sorted(f"U_{i} → {o}" for (i, o) in p.paths if i != o)
    lines = [
        "# Closed-loop validation",
        "",
        f"Controller `{controller_path}` on the plant of `{model_path}`: {verdict} "
        f"(settling time {spec_ms:.3g} ms in the ±{result.settling_band:.0%} band, tolerance "
        f"{result.tolerance:.0%}; design: {result.design or 'not stated'}).",
        "",
        f"Plant: sample time {p.sample_time_s * 1e3:.3g} ms, coupling paths "
        f"{', '.join(coupling) if coupling else 'none (two independent axes)'}, sensor noise "
        + ", ".join(f"{ax} {p.noise_std_um.get(ax, 0.0):.3g} µm" for ax in result.axes)
        + f", quantum {p.quantum_um:.3g} µm, voltage limits {_limits_text(p, result.axes)}. Metrics on the true "
        "deflection (the sensor adds its noise).",
        "",
        "## Summary per axis",
        "",
        _md_table(header, rows),
        "",
    ]
    if result.reasons:
        lines += ["## Why it missed the spec", ""] + [f"- {r}." for r in result.reasons] + [""]
    lines += [
        "## Figures",
        "",
        "![Step responses](steps.png)",
        "",
        "*Step responses (cf. paper fig. 9): direct axes (a, d) and coupled axes (b, c); dashed the reference, "
        "shaded the settling band, dotted the spec and dash-dotted spec + tolerance.*",
        "",
        "![Series of steps](series.png)",
        "",
        "*A series of steps on both axes (cf. paper fig. 10) and the voltages.*",
        "",
        "![Output disturbance](disturbance.png)",
        "",
        "*Step output disturbances, rejected by the IMC loop (paper eq. 9).*",
        "",
    ]
    if result.coupling_record is not None:
        lines += [
            "Coupling: the nominal columns are what synth-imc predicted on the identified model (cross paths "
            "linearised) for this controller and for the same design without cross terms; the controller "
            + (f"cancels the coupling paths with cross terms (a {len(result.axes)}x{len(result.axes)} IMC, "
               "CONTROLLER.json version 2)."
               if result.decoupled else "has no cross terms (the coupling is rejected as a disturbance)."),
            "",
        ]
    if tracked:
        rows_t = []
        for name, ms in result.tracking.items():
            for m in ms:
                off = [x for x in result.tracking_without_compensator.get(name, []) if x.axis == m.axis]
                pre = [x for x in result.tracking_prefiltered.get(name, []) if x.axis == m.axis]
                rows_t.append([name, m.axis, f"{m.range_um:.3g}", f"{m.rms_error_um:.3g}", f"{m.rms_error_of_range:.2%}",
                               f"{m.max_error_um:.3g}",
                               "–" if m.amplitude_ratio is None else f"{m.amplitude_ratio:.4f}",
                               "–" if m.phase_lag_deg is None else f"{m.phase_lag_deg:.2f}",
                               f"{off[0].rms_error_of_range:.2%}" if off else "–",
                               f"{pre[0].rms_error_of_range:.2%}" if pre else "–"])
        lines += ["## Tracking the user's references", "",
                  _md_table(["run", "axis", "range (µm)", "error RMS (µm)", "RMS / range", "error max (µm)",
                             "amplitude ratio", "phase lag (°)", "RMS / range without the compensator",
                             "RMS / range, scan prefiltered"], rows_t),
                  ""]
        lines += [f"![{name}]({name}.png)\n" for name in tracked]
    lines += [
        "## Every step",
        "",
        _md_table(["experiment", "axis", "kind", "at (ms)", "size (µm)", "settling (ms)", "static error (µm)",
                   "overshoot (%)", "coupling peak"], step_rows),
        "",
    ]
    md = out / "validation.md"
    write_bytes_atomic(md, "\n".join(lines).encode("utf-8"))
    return {"markdown": md, "figures": figs}
