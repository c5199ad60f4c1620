"""`piezo-ident fit-dynamics`: K, D(s) (D(0) = 1) and an input delay from steps, a broadband record or an FRF."""

from __future__ import annotations

from pathlib import Path

import click

from .common import PiezoCommand, AXIS, emit, json_option, recording_options, writable_file, writable_folder


@click.command("fit-dynamics", cls=PiezoCommand)
@click.argument("data", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--axis", type=AXIS, required=True, help="Output axis whose column is fitted.")
@click.option("-o", "--output", "model_path", required=True, type=click.Path(dir_okay=False), callback=writable_file, metavar="MODEL.json",
              help="Model file; only axes.<axis>.dynamics (or the coupling path) is replaced.")
@click.option("--zeros", "n_zeros", type=click.IntRange(min=0), default=None,
              help="Number of zeros of D(s) [default: chosen from the data].")
@click.option("--poles", "n_poles", type=click.IntRange(min=1), default=None,
              help="Number of poles of D(s) [default: chosen from the data, up to 6 for steps, 8 for broadband "
                   "records, 24 for frequency responses].")
@click.option("--kind", type=click.Choice(["auto", "step", "broadband", "frf"]), default="auto", show_default=True,
              help="The kind of data: auto decides by the data (see above).")
@click.option("--delay", type=click.Choice(["auto", "fit", "none"]), default="auto", show_default=True,
              help="Input delay: auto fits one when the data show it, fit always, none never.")
@click.option("--validate", "validate_paths", multiple=True, type=click.Path(dir_okay=False), metavar="DATA2",
              help="Another step recording to compute the same metrics on (repeatable; step fits).")
@click.option("--from-axis", type=AXIS, default=None,
              help="Input axis of a coupling path (e.g. --axis z --from-axis y fits U_y -> z).")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), callback=writable_folder, default=None, metavar="DIR",
              help="Write figures (PNG) into DIR: the step against the model, the Bode plot against the FRF, "
                   "or a zoom and the residual spectrum of a broadband record.")
@click.option("--voltage-limits", nargs=2, type=float, default=None, metavar="LO HI",
              help="Input range of the amplifier in V (default: MODEL.json's, else the plan's when DATA are files of "
                   "a plan, else -10 10: an input outside it is refused); for a direct path it is stored as "
                   "axes.<axis>.voltage_limits, the limits synth-imc and validate use.")
@click.option("--band", "band_hz", nargs=2, type=float, default=None, metavar="LO HI",
              help="Fit a frequency response only within LO..HI Hz (its error there is the headline).")
@click.option("--weighting", type=click.Choice(["relative", "absolute", "coherence"]), default=None,
              help="Error a frequency-response fit minimises [default: coherence when the file has one, else "
                   "relative].")
@click.option("--freq-col", default=None, metavar="NAME",
              help="Frequency column of a frequency-response file (default f, freq or frequency).")
@click.option("--freq-unit", type=click.Choice(["hz", "rad/s"]), default=None,
              help="Unit of a frequency column without a header unit [default: hz].")
@click.option("--response-col", "response_cols", multiple=True, metavar="QUANTITY=NAME",
              help="A response column of a frequency-response file named for its quantity: re, im, mag, mag_db, "
                   "phase_deg, phase_rad or coherence (repeatable, e.g. --response-col mag=Gain "
                   "--response-col phase_deg=Phase).")
@click.option("--verbose", is_flag=True, help="List the candidate orders the fit chose from.")
@recording_options
@json_option
def fit_dynamics(data, axis, model_path, n_zeros, n_poles, kind, delay, validate_paths, from_axis, plot_dir,
                 voltage_limits, band_hz, weighting, freq_col, freq_unit, response_cols, verbose, time_col, input_col, output_col, output_unit, sensor_gain_um_per_v, sample_time_s,
                 trust_units, as_json) -> None:
    """Fit K, D(s) (D(0) = 1, any order) and an input delay to DATA.

    DATA are step recordings (one or more steps per file; all files fitted
    together), one broadband recording (chirp, multisine, PRBS), or one
    frequency-response file (columns f and re/im or mag/phase, optional
    coherence).  The data decide which: a file with a frequency column and a
    response but no time column is a frequency response; a time recording
    whose input is piecewise constant with at most 50 steps is a step
    recording; any other input is broadband (refused when it excites too few
    frequencies for the model).  --kind forces one.  For a frequency
    response, --sample-time T says it was measured on the sampled rig.  The
    orders not given are chosen by BIC against the noise level (a lightly
    damped mode is kept as two poles, not replaced by zeros).

    The result goes to axes.<axis>.dynamics of MODEL.json, or to
    axes.<axis>.coupling.<from>.dynamics with --from-axis.

    Recordings in which several inputs u_<name> move (multisines played on
    every input at once, several realisations as several files) are fitted
    jointly: every path into --axis in one least squares over all inputs,
    the direct path into axes.<axis>.dynamics, each other into
    axes.<axis>.coupling.<from>.dynamics (--from-axis or --input-col fits
    one path instead).
    """
    from piezo_ident.identify.dynamics import fit_axis_dynamics
    from piezo_ident.identify.dynamics.miso import joint_fit_wanted
    from piezo_ident.io.modelfile import path_section, update_model

    if joint_fit_wanted(data, from_axis=from_axis, input_col=input_col, kind=kind):
        from piezo_ident.identify.dynamics.miso import fit_and_write_miso

        fit = fit_and_write_miso(data, axis, model_path, n_zeros=n_zeros, n_poles=n_poles, time_col=time_col,
                                 output_unit=output_unit, sample_time_s=sample_time_s,
                                 sensor_gain_um_per_v=sensor_gain_um_per_v, validate_paths=validate_paths,
                                 plot_dir=plot_dir)
        emit(fit.summary(), as_json, fit.text() + f"\n  wrote axes.{axis}.dynamics and the coupling paths "
                                                  f"{', '.join(a for a in fit.inputs if a != axis)} to {model_path}")
        return
    fit = fit_axis_dynamics(data, axis, model_path=model_path, from_axis=from_axis, n_zeros=n_zeros, n_poles=n_poles,
                            validate_paths=validate_paths, time_col=time_col, input_col=input_col,
                            output_col=output_col, output_unit=output_unit, sample_time_s=sample_time_s,
                            sensor_gain_um_per_v=sensor_gain_um_per_v, kind=kind, delay=delay,
                            voltage_limits_v=tuple(voltage_limits) if voltage_limits else None,
                            band_hz=tuple(band_hz) if band_hz else None, weighting=weighting,
                            frf_columns=_frf_columns(freq_col, response_cols), frequency_unit=freq_unit,
                            trust_units=trust_units)
    doc = update_model(model_path, axis, "dynamics", fit.section, coupling_from=fit.from_axis,
                       axis_fields=fit.axis_fields())
    summary = dict(fit.summary, kind_reason=fit.kind_reason)
    text = f"{fit.kind} fit ({fit.kind_reason})\n" + fit.text(verbose)
    if plot_dir is not None:
        from piezo_ident.report.dynamics import plot_dynamics_fit

        Path(plot_dir).mkdir(parents=True, exist_ok=True)   # checked writable before the fit (writable_folder)
        stem = f"dynamics_{axis}" + (f"_from_{fit.from_axis}" if fit.from_axis else "")
        figures = plot_dynamics_fit(fit, plot_dir, stem)
        summary["figures"] = [str(f) for f in figures]
        text += "\n  figures: " + ", ".join(str(f) for f in figures)
    fields = fit.axis_fields()
    if fields and fit.voltage_limits.source == "plan":
        lo, hi = fields["voltage_limits"]
        text += f"\n  voltage limits {lo:g} to {hi:g} V from {fit.voltage_limits.where}, written to axes.{axis}.voltage_limits"
    if "hysteresis" not in path_section(doc, axis, fit.from_axis):
        text += ("\n  next: fit-hysteresis on a sine recording of the path (it uses this D(s)); synth-imc and "
                 "validate need both")
    emit(summary, as_json, text + f"\n  wrote {fit.where} to {model_path}")


def _frf_columns(freq_col, response_cols) -> dict | None:
    """``{quantity: column}`` from --freq-col and the QUANTITY=NAME of --response-col (a usage error if malformed)."""
    out = {"f": freq_col} if freq_col else {}
    for item in response_cols:
        quantity, sep, name = item.partition("=")
        if not sep or not quantity.strip() or not name.strip():
            raise click.BadParameter(f"{item!r} is not QUANTITY=NAME (e.g. mag=Gain)", param_hint="--response-col")
        out[quantity.strip().lower()] = name.strip()
    return out or None
