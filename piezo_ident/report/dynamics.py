"""Figures of a dynamic fit, one kind each: the step against the model with the residual (paper fig. 3),
the Bode plot of the fit against a measured frequency response (with its coherence), and measured against
model for a broadband record (a zoom, and the spectra of the output and of the residual).

matplotlib is imported inside the functions, with the Agg backend (no display needed).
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
    from piezo_ident.report.common import fixed_layout, pyplot, save_figure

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
            delay = f"; delay {1e3 * d.delay_s:.3g} ms" if d.delay_s > 0 else ""
            ax1.set_title(f"{Path(rec.source).name} ({kind}): fit {fit:.2f} %\n"
                          f"zeros {zs}; poles {ps} rad/s; K = {fitter.static_gain_:.4g} µm/V{delay}", fontsize=9)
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
            fixed_layout(fig, left=1.1, right=0.15, top=0.6, bottom=0.55, wspace=0.9, hspace=0.8)
            name = f"{stem}_{i + 1}.png" if kind == "fit" else f"{stem}_validation_{i + 1}.png"
            path = out_dir / name
            written.append(save_figure(fig, path))
    return written


def plot_dynamics_fit(fit, out_dir, stem: str = "dynamics") -> list[Path]:
    """The figures of an :class:`~piezo_ident.identify.dynamics.AxisDynamicsFit`, by its kind.

    Step fits: :func:`plot_step_fit`; frequency responses: :func:`plot_frf_fit`; broadband records:
    :func:`plot_broadband_fit`.

    Returns
    -------
    list of Path
        The PNG files written.
    """
    if fit.kind == "step":
        return plot_step_fit(fit.fitter, out_dir, stem, validation=fit.validation_data)
    if fit.kind == "frf":
        return [plot_frf_fit(fit.estimate, fit.data[0], Path(out_dir) / f"{stem}_bode.png",
                             sampled=bool(fit.section.get("sampled")))]
    return plot_broadband_fit(fit.estimate, fit.data[0], out_dir, stem)


def _title(est) -> str:
    d = est.dynamics
    modes = ", ".join(f"{m['frequency_hz']:.4g} Hz ζ {m['damping']:.2g}" for m in est.modes) or "none"
    return (f"K = {est.static_gain:.4g} µm/V, {d.zeros.size} zeros, {d.poles.size} poles, delay "
            f"{1e3 * est.delay_s:.3g} ms; modes: {modes}")


def plot_frf_fit(est, frf, path, sampled: bool = False) -> Path:
    """Bode plot of the fitted ``K D(jω) e^(-jω delay)`` against a measured frequency response.

    Magnitude (µm/V, log-log) and phase (degrees, unwrapped, the fit's phase on the same branch as the data)
    on top of each other, the relative complex error ``|G/H - 1|`` and the coherence (when the file has one)
    below.

    Parameters
    ----------
    est : DynamicsEstimate
        The fit.
    frf : FrequencyResponse
        The measured response (:func:`piezo_ident.io.frf.read_frequency_response`).
    path : path-like
        The PNG to write.
    sampled : bool
        The response was measured on the sampled rig: the model is drawn as its ZOH-sampled response.
    """
    from piezo_ident.report.common import pyplot, save_figure

    plt = pyplot()
    f = np.asarray(frf.frequency_hz)
    h = np.asarray(frf.response_um_per_v)
    fine = np.geomspace(f[0], f[-1], 2000)
    if sampled and est.sample_time_s:
        g_fine = _sampled_response(est, fine)
        g = _sampled_response(est, f)
    else:
        g_fine, g = est.frequency_response(fine), est.frequency_response(f)
    ph_h = np.degrees(np.unwrap(np.angle(h)))
    ph_g = np.degrees(np.unwrap(np.angle(g_fine)))
    ph_g += 360.0 * np.round((ph_h[0] - np.interp(f[0], fine, ph_g)) / 360.0)
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.4]})
    ax1, ax2, ax3 = axes
    ax1.loglog(f, np.abs(h), "o", ms=2.5, color="0.35", label="measured")
    ax1.loglog(fine, np.abs(g_fine), "-", lw=1.0, color="C1", label="fit K·D(s)·e^(-s·delay)")
    ax1.set_ylabel("|G| (µm/V)")
    ax1.legend(loc="lower left", fontsize=8)
    ax1.grid(alpha=0.3, which="both")
    ax1.set_title(f"{Path(frf.source).name}: relative error {100 * est.metrics['relative_error_rms']:.3g} % RMS\n"
                  + _title(est), fontsize=9)
    ax2.semilogx(f, ph_h, "o", ms=2.5, color="0.35")
    ax2.semilogx(fine, ph_g, "-", lw=1.0, color="C1")
    ax2.set_ylabel("phase (deg)")
    ax2.grid(alpha=0.3, which="both")
    ax3.loglog(f, np.maximum(np.abs(g / h - 1.0), 1e-6), "-", lw=0.8, color="C3", label="|G/H - 1|")
    ax3.set_ylabel("rel. error")
    ax3.set_xlabel("frequency (Hz)")
    ax3.grid(alpha=0.3, which="both")
    if frf.coherence is not None:
        ax3b = ax3.twinx()
        ax3b.semilogx(f, frf.coherence, "-", lw=0.8, color="C2", label="coherence")
        ax3b.set_ylim(0.0, 1.05)
        ax3b.set_ylabel("coherence", color="C2")
        ax3b.tick_params(axis="y", colors="C2")
    ax3.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def _sampled_response(est, frequency_hz):
    b, a = est.delayed_dynamics.sensor_tf(est.sample_time_s)
    zinv = np.exp(-2j * np.pi * np.asarray(frequency_hz) * est.sample_time_s)
    return est.static_gain * np.polyval(b[::-1], zinv) / np.polyval(a[::-1], zinv)


def broadband_prediction(est, input_v, output_um=None) -> np.ndarray:
    """The model's output (µm) for a broadband input: the offset at 0 V plus ``K D(s) e^(-s delay)`` of the input.

    As in the fit, the response is from rest at the first input plus the free response of an initial state;
    with ``output_um`` that state is estimated by linear least squares on the measured output (the fit's own
    estimate is not stored), else the record is taken to start at rest at its first input.
    """
    from scipy.signal import lfilter, lfilter_zi

    u = np.asarray(input_v, dtype=float)
    b, a = est.delayed_dynamics.sensor_tf(est.sample_time_s)
    zi = lfilter_zi(b, a) * u[0] if a.size > 1 else None
    y = lfilter(b, a, u, zi=zi)[0] if zi is not None else lfilter(b, a, u)
    pred = est.metrics.get("offset_um", 0.0) + est.static_gain * y
    if output_um is None:
        return pred
    aa, _, cc, _ = est.delayed_dynamics.state_space(est.sample_time_s)
    if aa.size == 0:
        return pred
    free = np.zeros((u.size, aa.shape[0]))
    row = np.asarray(cc, dtype=float)
    for k in range(u.size):            # C A^k: the free response of each initial state
        free[k] = row
        row = row @ aa
        if not np.any(np.abs(row) > 1e-12 * np.max(np.abs(free[0]) + 1e-300)):
            break
    x0, *_ = np.linalg.lstsq(free, np.asarray(output_um, dtype=float) - pred, rcond=None)
    return pred + free @ x0


def plot_broadband_fit(est, rec, out_dir, stem: str = "dynamics") -> list[Path]:
    """Measured against model for a broadband record: the whole record, a zoom, and the residual spectrum.

    The model is :func:`broadband_prediction` with its initial state estimated on the record.  The zoom shows 200 samples in the middle of the record; the spectra (Welch) of the measured output and of
    the residual show what the model leaves: at the noise floor where it describes the data.

    Returns
    -------
    list of Path
        ``<stem>_broadband.png``.
    """
    from scipy.signal import welch

    from piezo_ident.report.common import fixed_layout, pyplot, save_figure

    plt = pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    u, y, ts = np.asarray(rec.input_v), np.asarray(rec.output_um), float(rec.sample_time_s)
    pred = broadband_prediction(est, u, y)
    res = y - pred
    skip = min(y.size // 10, int(np.ceil(25.0 / (max(np.min(np.abs(est.dynamics.poles.real)), 1e-12) * ts))))
    t_ms = np.arange(y.size) * ts * 1e3
    fig = plt.figure(figsize=(10, 8))
    grid = fig.add_gridspec(3, 1, height_ratios=[2, 2, 2])
    ax1 = fig.add_subplot(grid[0])
    ax1.plot(t_ms, y, "-", lw=0.6, color="0.55", label="measured")
    ax1.plot(t_ms, pred, "-", lw=0.6, color="C0", label="model (its initial state fitted)")
    ax1.set_ylabel("output (µm)")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    ax1.set_title(f"{Path(rec.source).name}: fit {est.metrics['fit_percent']:.2f} %, residual RMS "
                  f"{1e3 * est.metrics['residual_rms_um']:.3g} nm\n" + _title(est), fontsize=9)
    mid = max(y.size // 2 - 100, 0)
    sl = slice(mid, min(mid + 200, y.size))
    ax2 = fig.add_subplot(grid[1])
    ax2.plot(t_ms[sl], y[sl], ".", ms=3, color="0.55", label="measured")
    ax2.plot(t_ms[sl], pred[sl], "-", lw=1.2, color="C0", label="model")
    ax2.plot(t_ms[sl], res[sl] + np.mean(y[sl]), "-", lw=0.8, color="C3", label="residual (about the mean)")
    ax2.set_xlabel("time (ms)")
    ax2.set_ylabel("output (µm)")
    ax2.set_title("zoom: 200 samples", fontsize=8)
    ax2.legend(loc="upper right", fontsize=7)
    ax2.grid(alpha=0.3)
    ax3 = fig.add_subplot(grid[2])
    seg = int(min(1024, max(64, (y.size - skip) // 8)))
    f, pyy = welch(y[skip:] - np.mean(y[skip:]), fs=1.0 / ts, nperseg=seg)
    _, prr = welch(res[skip:] - np.mean(res[skip:]), fs=1.0 / ts, nperseg=seg)
    ax3.loglog(f[1:], np.sqrt(pyy[1:]) * 1e3, "-", lw=0.9, color="0.4", label="measured output")
    ax3.loglog(f[1:], np.sqrt(prr[1:]) * 1e3, "-", lw=0.9, color="C3", label="residual")
    ax3.set_xlabel("frequency (Hz)")
    ax3.set_ylabel("amplitude density (nm/√Hz)")
    ax3.legend(loc="lower left", fontsize=7)
    ax3.grid(alpha=0.3, which="both")
    fixed_layout(fig, left=1.1, right=0.15, top=0.6, bottom=0.55, hspace=0.65)
    return [save_figure(fig, out_dir / f"{stem}_broadband.png")]


def _root(r: complex) -> str:
    if r.imag == 0:
        return f"{r.real:.4g}"
    return f"{r.real:.4g}±{abs(r.imag):.4g}j"
