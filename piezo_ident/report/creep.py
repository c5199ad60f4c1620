"""The creep figure: a step-hold record against the model with and without creep."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piezo_ident.report.common import pyplot, save_figure


def plot_creep_hold(record, fit, path, *, block_s: float = 0.01) -> Path:
    """Measured hold record, the model without creep and with it (left), and the part after the first step
    that the fast model leaves, against log time (right).

    Parameters
    ----------
    record : piezo_ident.identify.creep.HoldRecord
    fit : piezo_ident.identify.creep.CreepFit
        From :func:`piezo_ident.identify.creep.fit_creep` with ``record`` among its records; its ``candidate``
        creep is drawn (labelled as not repeatable when the fit kept no creep).
    path : path-like
        The PNG to write.
    """
    plt = pyplot()
    ts = record.sample_time_s
    n = max(1, int(round(block_s / ts)))
    x, y = np.asarray(record.fast_um, float), np.asarray(record.measured_um, float)
    m = x.size // n
    t = (np.arange(m) + 0.5) * n * ts
    xb, yb = x[: m * n].reshape(m, n).mean(1), y[: m * n].reshape(m, n).mean(1)
    creep = fit.candidate
    lag = creep.lag_responses(x, ts)[: m * n].reshape(m, n, -1).mean(1) @ creep.weights
    y0, v = fit.offset_um[record.name], fit.drift_um_per_s[record.name]
    base = xb + y0 + (fit.fast_scale - 1.0) * (xb - xb[0]) + v * t
    with_creep = base + lag
    moved = np.nonzero(np.abs(xb - xb[0]) > 0.05 * np.ptp(xb))[0]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    a1.plot(t, yb, color="0.6", lw=0.8, label="measured")
    a1.plot(t, base, color="C1", lw=0.9, label="model without creep")
    a1.plot(t, with_creep, color="C0", lw=0.9, ls="--", label="model with creep")
    a1.set_xlabel("time [s]")
    a1.set_ylabel("output [µm]")
    a1.legend(fontsize=8, loc="best")
    a1.grid(alpha=0.3)
    a1.set_title(f"{Path(record.name).name}: RMS error {np.sqrt(np.mean((yb - base) ** 2)) * 1e3:.0f} nm without "
                 f"creep, {np.sqrt(np.mean((yb - with_creep) ** 2)) * 1e3:.0f} nm with", fontsize=9)
    if moved.size:
        k0 = max(moved[0] - 1, 0)          # the last block before the step
        nxt = np.nonzero(np.abs(np.diff(xb[k0 + 5:])) > 1e-3 * np.ptp(xb))[0]
        k1 = k0 + 5 + (nxt[0] if nxt.size else xb.size - k0 - 5)
        ta = t[k0:k1] - t[k0]
        keep = ta > 0.05
        a2.semilogx(ta[keep], (yb - base)[k0:k1][keep] * 1e3, color="0.6", lw=0.8, label="measured − fast model")
        a2.semilogx(ta[keep], lag[k0:k1][keep] * 1e3 - lag[k0] * 1e3, color="C0", lw=1.2, label="creep model")
        a2.axhline(0.0, color="C1", lw=0.9, label="model without creep")
        a2.set_title(f"after the first step ({xb[k1 - 1] - xb[k0]:+.1f} µm): total creep "
                     f"{fit.total * 100:.2f} ± {fit.total_std * 100:.2f} % of the step", fontsize=9)
    a2.set_xlabel("time after the step [s]")
    a2.set_ylabel("[nm]")
    a2.legend(fontsize=8, loc="best")
    a2.grid(alpha=0.3, which="both")
    verdict = "creep kept" if fit.repeatable else "no creep kept"
    fig.suptitle(f"{verdict}: {fit.conclusion}", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def creep_figures(plan_fit, model_plant, fig_dir) -> list:
    """The creep figure of every axis of a fitted plan with a step-hold record (none without one).

    The fast model is ``model_plant`` (the identified one) on the record's inputs; the creep fit is run
    again on it, as fit-all did.  Returns ``[(path, caption), ...]`` for the report.
    """
    from piezo_ident.identify.creep import HoldRecord, fit_creep, fit_with_creep
    from piezo_ident.models.creep import Creep

    plan = plan_fit.plan
    axes_doc = (getattr(plan_fit, "model", None) or {}).get("axes", {})
    holds = [e for e in plan.experiments if e.kind == "creep" and e.file in plan_fit.recordings]
    out = []
    for e in holds:
        rec = plan_fit.recordings[e.file]
        fast = model_plant.simulate({a: rec[f"u_{a}"] for a in ("y", "z")})
        for ax in plan.axes:
            hold = HoldRecord(e.file, fast[ax], rec[ax], plan.sample_time_s)
            kept = axes_doc.get(ax, {}).get("creep")
            # the creep the model kept (the hysteresis was refitted with it), else the fit on this record
            fit = (fit_with_creep(hold, Creep.from_dict(kept), str(kept.get("conclusion", "creep kept")))
                   if kept else fit_creep([hold]))
            path = plot_creep_hold(hold, fit, Path(fig_dir) / f"creep_{ax}.png")
            out.append((path, f"Axis {ax}: the step-hold record against the identified model without creep and "
                              f"with it; right, what the fast model leaves after the first step, in log time."))
    return out
