"""What fit-all prints: the summary table (one row per path and part) and the ``--json`` summary."""

from __future__ import annotations

from pathlib import Path


def fmt_root_std(value: complex, std_re: float, std_im: float) -> str:
    """``-2356 ± 21`` for a real root, ``-1571±1567j (± 12, ± 15)`` for a complex one (rad/s)."""
    v = complex(value)
    if v.imag == 0:
        return f"{v.real:.5g} ± {std_re:.2g}"
    return f"{v.real:.5g}{v.imag:+.5g}j (± {std_re:.2g}, ± {std_im:.2g})"


def roots_with_std(section: dict, kind: str) -> list:
    """``[(complex, std_re, std_im), ...]`` of a dynamics section's poles or zeros (``kind``: 'poles'/'zeros')."""
    stds = section.get("uncertainty", {}).get(f"{kind}_std") or []
    out = []
    for k, (re_, im) in enumerate(section.get(kind, [])):
        sr, si = (stds[k] if k < len(stds) else (float("nan"), float("nan")))
        out.append((complex(re_, im), float(sr), float(si)))
    return out


def _roots_text(section: dict) -> str:
    parts = []
    for kind in ("poles", "zeros"):
        roots = [r for r in roots_with_std(section, kind) if r[0].imag >= 0]
        if roots:
            parts.append(f"{kind} " + ", ".join(fmt_root_std(*r) for r in roots))
    delay = float(section.get("delay_s") or 0.0)
    if delay > 0.0:
        std = section.get("delay_std_s")
        parts.append(f"delay {1e3 * delay:.3g} ms" + (f" ± {1e3 * float(std):.2g}" if std else ""))
    return "; ".join(parts) or "–"


def path_summary(pf) -> dict:
    """The JSON summary of one :class:`~piezo_ident.identify.fit_all.PathFit`."""
    i, o = pf.path
    out = {"path": pf.label, "input_axis": i, "output_axis": o, "dynamics": None, "hysteresis": None,
           "broadband_check": None, "negligible": pf.negligible, "notes": list(pf.notes),
           "warnings": list(pf.warnings)}
    if pf.dynamics is not None:
        s, m = pf.dynamics.section, pf.dynamics.fitter.metrics_
        out["dynamics"] = {
            "file": Path(pf.dynamics.data[0].source).name, "orders": s["orders"],
            "fit_percent": m.fit_percent, "residual_rms_um": m.residual_rms_um,
            "static_gain": s["static_gain"], "static_gain_std": s.get("static_gain_std"),
            "poles": s["poles"], "poles_std": s.get("uncertainty", {}).get("poles_std"),
            "zeros": s["zeros"], "zeros_std": s.get("uncertainty", {}).get("zeros_std"),
            "delay_s": s.get("delay_s", 0.0), "noise_std_um": s.get("noise_std_um")}
    if pf.hysteresis is not None:
        s = pf.hysteresis.section
        met, val = s["metrics"], s.get("validation")
        out["hysteresis"] = {
            "file": s.get("source"), "n_operators": len(s["radii"]), "delay_samples": s.get("delay_samples", 0),
            "rms_error_um": met["rms_error_um"], "rms_error_pct": met["rms_error_pct"],
            "max_error_pct": met["max_error_pct"], "output_range_um": met["output_range_um"],
            "validation": None if val is None else {
                "file": val.get("source"), "rms_error_um": val["rms_error_um"],
                "rms_error_pct": val["rms_error_pct"], "max_error_um": val["max_error_um"],
                "max_error_pct": val["max_error_pct"]}}
    if pf.broadband is not None:
        out["broadband_check"] = pf.broadband.to_dict()
    return out


def plan_fit_summary(fit) -> dict:
    """The ``--json`` summary of a :class:`~piezo_ident.identify.fit_all.PlanFit`."""
    plan = fit.plan
    return {"plan_dir": str(fit.plan_dir), "model": str(fit.model_path), "complete": fit.complete,
            "sample_time": plan.sample_time_s, "rig_time_s": plan.total_duration_s,
            "recordings": sorted(fit.recordings), "missing": list(fit.missing),
            "paths": [path_summary(p) for p in fit.paths.values()],
            "notes": fit.notes, "warnings": fit.warnings}


def plan_fit_rows(fit) -> tuple[list, list]:
    """The summary table as ``(header, rows)``: per path, what was fitted from which file and how well."""
    header = ["path", "part", "fitted from", "fit", "RMS", "held out", "poles and zeros [rad/s] (± std)"]
    rows = []
    for pf in fit.paths.values():
        if pf.negligible is not None:
            rows.append([pf.label, "negligible", pf.negligible["source"], "–", "–", "–",
                         "below the sensor noise: left out of the model"])
            continue
        d, h, b = pf.dynamics, pf.hysteresis, pf.broadband
        if d is not None:
            m = d.fitter.metrics_
            o = d.section["orders"]
            rows.append([pf.label, f"dynamics {o['zeros']}/{o['poles']}", Path(d.data[0].source).name,
                         f"{m.fit_percent:.2f} %", f"{1e3 * m.residual_rms_um:.3g} nm", "–", _roots_text(d.section)])
        if h is not None:
            s = h.section
            met, val = s["metrics"], s.get("validation")
            held = "–" if val is None else (f"{1e3 * val['rms_error_um']:.3g} nm ({val['rms_error_pct']:.3f} %), "
                                             f"{val.get('source')}")
            rows.append([pf.label, f"hysteresis {len(s['radii'])} op.", s.get("source"), "–",
                         f"{1e3 * met['rms_error_um']:.3g} nm ({met['rms_error_pct']:.3f} %)", held,
                         f"delay {s.get('delay_samples', 0)} samples"])
        if b is not None:
            e = b.estimate
            rows.append([pf.label, "broadband check", b.file, f"{e.metrics['fit_percent']:.2f} %",
                         f"{1e3 * e.metrics['residual_rms_um']:.3g} nm", "–",
                         f"{'agrees' if b.agrees else 'DISAGREES'}: {b.sentence()}"])
        if d is None and h is None:
            rows.append([pf.label, "not fitted", "–", "–", "–", "–", "; ".join(pf.notes) or "–"])
    return header, rows


def plan_fit_table(fit) -> str:
    """The text fit-all prints: the table, the notes, and the model written."""
    header, rows = plan_fit_rows(fit)
    cols = list(zip(header, *rows))
    width = [max(len(str(c)) for c in col) for col in cols[:-1]]
    lines = ["  ".join(f"{str(c):<{w}}" for c, w in zip(header[:-1], width)) + "  " + header[-1]]
    for r in rows:
        lines.append("  ".join(f"{str(c):<{w}}" for c, w in zip(r[:-1], width)) + "  " + str(r[-1]))
    n = len(fit.plan.experiments)
    lines.append(f"{n - len(fit.missing)} of {n} recordings ({fit.plan.total_duration_s:.0f} s of rig time at "
                 f"{fit.plan.sample_time_s:g} s)" + (f"; missing: {', '.join(fit.missing)}" if fit.missing else ""))
    for note in fit.notes:
        lines.append(f"note: {note}")
    lines.append(f"wrote {fit.model_path}" + ("" if fit.complete else
                                               " (incomplete: a driven axis lacks its hysteresis or dynamics)"))
    return "\n".join(lines)
