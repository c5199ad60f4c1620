"""Figures of a hysteresis fit: measured vs model loops (paper fig. 5), compensated linearity (fig. 7-a).

matplotlib is imported inside the functions, with the Agg backend (no display needed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piezo_ident.models.hysteresis import delayed
from piezo_ident.identify.hysteresis.bank import model_output
from piezo_ident.identify.hysteresis.metrics import line_fit
from piezo_ident.identify.hysteresis.transients import output_mask
from piezo_ident.report.common import fixed_layout, pyplot, save_figure


def _thin(n: int, max_points: int = 20_000) -> slice:
    return slice(None, None, max(1, n // max_points))


def plot_fit(fit, out_dir) -> list[Path]:
    """Write the figures of a fit into ``out_dir`` (created if needed).

    Parameters
    ----------
    fit : piezo_ident.identify.hysteresis.AxisHysteresisFit
    out_dir : path-like

    Returns
    -------
    list of Path
        ``hysteresis_<path>_loops.png`` (measured vs model output against the
        input voltage, and the error over time) and, for an invertible model,
        ``hysteresis_<path>_compensated.png`` (the linearity with the inverse
        in front of the actuator; direct paths only).

    References
    ----------
    Paper fig. 5 and fig. 7-a.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tag = f"{fit.from_axis}{fit.axis}" if fit.from_axis else fit.axis
    paths = [plot_loops(fit, out_dir / f"hysteresis_{tag}_loops.png")]
    if fit.from_axis is None and fit.fitter.model_.is_invertible():   # a coupling path is never inverted
        paths.append(plot_compensated(fit, out_dir / f"hysteresis_{tag}_compensated.png"))
    return paths


def plot_loops(fit, path) -> Path:
    """Measured and model output against the input (fig. 5), with the error over time."""
    plt = pyplot()
    f = fit.fitter
    model, met = f.model_, f.metrics_
    data = fit.data
    u, y, ts = data.input_v, data.output_um, data.sample_time_s
    pred = model_output(model, u, ts, fit.dynamics)
    first = met.first_sample
    sl = _thin(u.size - first)
    t = np.arange(u.size) * ts
    ud = delayed(u, model.delay_samples)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [1.2, 1]})
    # the model as a wide translucent band underneath, the measured samples on top of it: where the model is
    # good the dots run inside the band and both show (drawn the other way round, the line hid the data)
    ax1.plot(ud[first:][sl], pred[first:][sl], "-", lw=4.0, alpha=0.35, color="C1", zorder=2,
             solid_capstyle="butt", label=f"PI model, n = {model.n_operators}")
    ax1.plot(ud[first:][sl], y[first:][sl], ".", ms=1.2, alpha=0.5, color="k", mew=0, zorder=3, label="measured")
    ax1.set_xlabel(f"input voltage (delayed {model.delay_samples} samples) [V]")
    ax1.set_ylabel(f"output {fit.axis} [µm]")
    path_name = f"U_{fit.from_axis} → {fit.axis}" if fit.from_axis else f"U_{fit.axis} → {fit.axis}"
    ax1.set_title(f"{path_name}: measured and model loops")
    ax1.legend(loc="best", markerscale=6)
    ax1.grid(alpha=0.3)
    err = y - pred
    ax2.plot(t[first:][sl], err[first:][sl], lw=0.6, color="C3")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("measured − model [µm]")
    for k, (t0, t1) in enumerate(f.result_.excluded_s):
        ax2.axvspan(t0, t1, color="0.6", alpha=0.3, lw=0, label="transient, left out" if k == 0 else None)
    if f.result_.excluded_s:
        ax2.legend(loc="upper right", fontsize=8)
    ax2.set_title(f"error: RMS {met.rms_error_um:.3g} µm ({met.rms_error_pct:.2f} %), "
                  f"max {met.max_error_um:.3g} µm ({met.max_error_pct:.2f} %)", fontsize=9)
    ax2.grid(alpha=0.3)
    dyn = "dynamics D(s) accounted for" if met.dynamics_accounted else "no dynamics"
    fig.suptitle(f"{Path(data.source).name}: straight line would leave RMS {met.line_rms_error_pct:.2f} %, "
                 f"max {met.line_max_error_pct:.2f} % of range; {dyn}", fontsize=9)
    fixed_layout(fig, left=1.1, right=0.15, top=0.7, bottom=0.55, wspace=1.15)
    return save_figure(fig, path, dpi=120)


def plot_compensated(fit, path) -> Path:
    """Linearity without and with the compensator (fig. 7-a).

    Left: the measured output against the best straight-line reference of the
    applied voltage (the uncompensated actuator).  Right: the measured output
    against the reference ``v = H(u)`` for which the compensator H^-1 outputs
    exactly the applied voltage ``u``: what the compensated actuator would do on
    this recording, which is the fit's residual seen as linearity (the points
    are labelled so; no compensated run was measured).  The model-only check
    ``H(H^-1(v))`` for a sine reference over the range is printed in the title.
    """
    plt = pyplot()
    f = fit.fitter
    model, met = f.model_, f.metrics_
    data = fit.data
    u, y, ts = data.input_v, data.output_um, data.sample_time_s
    first = met.first_sample
    d = model.delay_samples
    ud = delayed(u, d)
    # the samples the fit's errors count: after the start, outside the transients it left out
    keep = first + np.flatnonzero(output_mask(u.size, getattr(f, "transients_", []))[first:])
    ref_comp = model_output(model, u, ts, fit.dynamics)[keep]
    ys = y[keep]
    _, coef = line_fit(ud[keep], ys)
    ref_line = coef[0] * ud[keep] + coef[1]
    # model-only identity check: a sine reference over the fitted output range through H^-1 then H
    lo, hi = float(ref_comp.min()), float(ref_comp.max())
    k = np.arange(4000)
    v = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.sin(2 * np.pi * k / 2000.0)
    inv = model.inverse()
    back = model.output(inv.output(v), apply_delay=False)
    ident_err = float(np.max(np.abs(back - v)))
    rng = float(np.ptp(ys))

    def stats(ref):
        e = ys - ref
        return 100 * np.sqrt(np.mean(e ** 2)) / rng, 100 * np.max(np.abs(e)) / rng

    sl = _thin(ys.size)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    panels = ((axes[0], ref_line, "uncompensated (best straight line)", "measured against the line",
               "reference: best straight line of the voltage [µm]"),
              (axes[1], ref_comp, "with the PI compensator H⁻¹, predicted from the fit", "measured against the model "
               "H(u): the fit residual", "reference v = H(u), the model's output [µm]"))
    for ax, ref, title, label, xlabel in panels:
        rms, mx = stats(ref)
        # the ideal line as a wide pale band underneath, so the points show on top of it
        ax.plot([lo, hi], [lo, hi], color="0.8", lw=5, solid_capstyle="butt", zorder=1,
                label="ideal: output = reference")
        ax.plot(ref[sl], ys[sl], ".", ms=1.5, color="C0" if ax is axes[1] else "0.4", zorder=3, label=label)
        ax.set_title(f"{title}\nerror RMS {rms:.2f} %, max {mx:.2f} % of range", fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"output {fit.axis} [µm]")
        ax.tick_params(labelleft=True)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", markerscale=6, fontsize=8)
    fig.suptitle(f"compensated linearity (paper fig. 7-a); model-only check max |H(H⁻¹(v)) − v| = "
                 f"{ident_err:.1e} µm", fontsize=9)
    fixed_layout(fig, left=1.1, right=0.15, top=0.8, bottom=0.55, wspace=1.15)
    return save_figure(fig, path, dpi=120)
