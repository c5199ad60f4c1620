"""`piezo-ident fit-hysteresis`: Prandtl-Ishlinskii model and its exact inverse from a sine recording."""

from __future__ import annotations

import click

from .common import PiezoCommand, AXIS, emit, json_option, recording_options, writable_file, writable_folder


@click.command("fit-hysteresis", cls=PiezoCommand)
@click.argument("data", type=click.Path(dir_okay=False))
@click.option("--axis", type=AXIS, required=True, help="Output axis of the path.")
@click.option("-o", "--output", "model_path", required=True, type=click.Path(dir_okay=False), callback=writable_file,
              metavar="MODEL.json", help="Model file to write into (created, or merged: only this section changes).")
@click.option("--operators", default="15", show_default=True, metavar="N|auto",
              help="Number of play operators, or 'auto' to choose it from held-out error.")
@click.option("--validate", "validate_path", type=click.Path(dir_okay=False), default=None, metavar="DATA2",
              help="Held-out recording (same columns) for validation metrics.")
@click.option("--delay", default="auto", show_default=True, metavar="auto|N",
              help="Input-to-output delay in samples, or 'auto' to estimate it.")
@click.option("--start", "start_s", type=float, default=None, metavar="S",
              help="Exclude the start-up before S seconds from the fit (the initial state is estimated either way).")
@click.option("--monotone", is_flag=True, help="Also require w_i >= 0 for i >= 2 (monotone branches).")
@click.option("--with-dynamics", is_flag=True,
              help="Require the path's dynamics from MODEL.json (used anyway when present).")
@click.option("--from-axis", type=AXIS, default=None,
              help="Input axis of a coupling path (e.g. --axis z --from-axis y fits U_y -> z).")
@click.option("--voltage-limits", nargs=2, type=float, default=None, metavar="LO HI",
              help="Input range of the amplifier in V (default: MODEL.json's, else the plan's when DATA is a file of "
                   "a plan, else -10 10: an input outside it is refused); for a direct path it is stored as "
                   "axes.<axis>.voltage_limits, the limits synth-imc and validate use.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), callback=writable_folder, default=None, metavar="DIR",
              help="Write figures: measured vs model loops, compensated linearity.")
@recording_options
@json_option
def fit_hysteresis(data, axis, model_path, operators, validate_path, delay, start_s, monotone, with_dynamics,
                   from_axis, voltage_limits, plot_dir, time_col, input_col, output_col, output_unit,
                   sensor_gain_um_per_v, sample_time_s, trust_units, as_json) -> None:
    """Fit a Prandtl-Ishlinskii hysteresis model (and its inverse) to a sine recording.

    Writes axes.<axis>.hysteresis of MODEL.json (axes.<axis>.coupling.<from>.hysteresis with --from-axis):
    radii, weights, offset, initial state, delay, fit and validation metrics and the inverse.
    """
    from piezo_ident.identify.hysteresis.from_files import fit_axis_hysteresis, summary_text
    from piezo_ident.io.modelfile import update_model

    fit = fit_axis_hysteresis(
        data, axis, model_path=model_path, from_axis=from_axis, validate_path=validate_path,
        operators=operators, delay=delay, start_s=start_s, monotone=monotone, with_dynamics=with_dynamics,
        voltage_limits_v=tuple(voltage_limits) if voltage_limits else None, time_col=time_col,
        input_col=input_col, output_col=output_col, output_unit=output_unit, sample_time_s=sample_time_s,
        sensor_gain_um_per_v=sensor_gain_um_per_v, trust_units=trust_units)
    figures = []
    if plot_dir is not None:
        from piezo_ident.report.hysteresis import plot_fit

        figures = [str(p) for p in plot_fit(fit, plot_dir)]
    # the stated range of a direct path is the amplifier's: synth-imc and validate clip to it
    update_model(model_path, axis, "hysteresis", fit.section, coupling_from=fit.from_axis,
                 axis_fields=fit.axis_fields())
    summary = dict(fit.summary, model=str(model_path), figures=figures)
    text = summary_text(fit, model_path) + "".join(f"\nfigure {p}" for p in figures)
    emit(summary, as_json, text)
