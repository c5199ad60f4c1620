"""Figures of a dynamic fit: measured vs model step response with the residual (paper fig. 3).

matplotlib is imported inside the function, with the Agg backend (no display needed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_step_fit(fitter, out_dir, stem: str = "dynamics", validation=None) -> list[Path]:
    """One PNG per recording: measured and model step response on top, residual below.

    Parameters
    ----------
    fitter : StepFit
        A fitted :class:`piezo_ident.identify.dynamics.StepFit`.
    out_dir : path-like
        Folder (created if needed).
    stem : str
        File-name stem; files are ``<stem>_<i>.png`` (``<stem>_validation_<i>.png`` for validation data).
    validation : data accepted by :meth:`StepFit.fit`, optional
        Recordings to plot against the model with re-fitted levels.

    Returns
    -------
    list of Path
        The files written.
    """
    from piezo_ident.identify.dynamics.metrics import fit_percent
    from piezo_ident.identify.dynamics.records import as_step_records
    from piezo_ident.report.common import pyplot, save_figure

    plt = pyplot()

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fitter._check_fitted()
    sets = [("fit", fitter.predictions_, fitter.records_, fitter.steps_, fitter.metrics_.per_record_fit_percent)]
    if validation is not None:
        recs = as_step_records(validation)
        preds, steps, _ = fitter._linear_refit(recs)     # the predictions of predict(), with their steps
        fits = [fit_percent(r.output_um, p - r.output_um) for p, r in zip(preds, recs)]
        sets.append(("validation", preds, recs, steps, fits))
    d = fitter.dynamics_
    written = []
    for kind, preds, recs, steps, fits in sets:
        for i, (pred, rec, rec_steps, fit) in enumerate(zip(preds, recs, steps, fits)):
            t_ms = np.arange(rec.output_um.size) * rec.sample_time_s * 1e3
            fig = plt.figure(figsize=(10, 6))
            grid = fig.add_gridspec(2, 2, width_ratios=[3, 1], height_ratios=[3, 1.4])
            ax1 = fig.add_subplot(grid[0, 0])
            ins = fig.add_subplot(grid[0, 1])
            ax2 = fig.add_subplot(grid[1, :])
            ax1.plot(t_ms, rec.output_um, ".", ms=2.5, color="0.55", label="measured")
            ax1.plot(t_ms, pred, "-", lw=1.4, color="C0", label="model: baseline + K ΔU · D(s) step")
            ax1.set_ylabel("output (µm)")
            ax1.set_xlabel("time (ms)")
            zs = ", ".join(_root(z) for z in d.zeros if z.imag >= 0) or "none"
            ps = ", ".join(_root(p) for p in d.poles if p.imag >= 0)
            ax1.set_title(f"{Path(rec.source).name} ({kind}): fit {fit:.2f} %\n"
                          f"zeros {zs}; poles {ps} rad/s; K = {fitter.static_gain_:.4g} µm/V", fontsize=9)
            ax1.legend(loc="best", fontsize=8)
            ax1.grid(alpha=0.3)
            # the first samples after the first step: where the zeros show (non-minimum-phase dip)
            k0 = rec_steps[0].start_index
            lo, hi = max(k0 - 5, 0), min(k0 + 30, rec.output_um.size)
            ins.plot(t_ms[lo:hi], rec.output_um[lo:hi], ".", ms=4, color="0.55")
            ins.plot(t_ms[lo:hi], pred[lo:hi], "-", lw=1.2, color="C0")
            ins.set_title("first samples after the step", fontsize=8)
            ins.set_xlabel("time (ms)", fontsize=8)
            ins.set_ylabel("output (µm)", fontsize=8)
            ins.tick_params(labelsize=7)
            ins.grid(alpha=0.3)
            res_nm = (rec.output_um - pred) * 1e3
            ax2.plot(t_ms, res_nm, "-", lw=0.7, color="C3")
            ax2.axhline(0.0, color="k", lw=0.6)
            ax2.set_ylabel("residual (nm)")
            ax2.set_xlabel("time (ms)")
            ax2.grid(alpha=0.3)
            ax2.set_title(f"residual RMS {np.sqrt(np.mean(res_nm ** 2)):.3g} nm", fontsize=8)
            fig.tight_layout()
            name = f"{stem}_{i + 1}.png" if kind == "fit" else f"{stem}_validation_{i + 1}.png"
            path = out_dir / name
            written.append(save_figure(fig, path))
    return written


def _root(r: complex) -> str:
    if r.imag == 0:
        return f"{r.real:.4g}"
    return f"{r.real:.4g}±{abs(r.imag):.4g}j"
