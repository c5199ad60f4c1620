"""`piezo-ident fit-dynamics`: D(s) (zeros, poles, D(0) = 1) and K from step recordings (contract section 2)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import AXIS, emit, json_option, recording_options


@click.command("fit-dynamics")
@click.argument("data", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--axis", type=AXIS, required=True, help="Output axis whose column is fitted.")
@click.option("-o", "--output", "model_path", required=True, type=click.Path(dir_okay=False), metavar="MODEL.json",
              help="Model file; only axes.<axis>.dynamics (or the coupling path) is replaced.")
@click.option("--zeros", "n_zeros", type=click.IntRange(min=0), default=None,
              help="Number of zeros of D(s) [default 2; coupling paths: chosen by BIC].")
@click.option("--poles", "n_poles", type=click.IntRange(min=1), default=None,
              help="Number of poles of D(s) [default 2; coupling paths: chosen by BIC].")
@click.option("--validate", "validate_paths", multiple=True, type=click.Path(dir_okay=False), metavar="DATA2",
              help="Another step recording to compute the same metrics on (repeatable).")
@click.option("--from-axis", type=AXIS, default=None,
              help="Input axis of a coupling path (e.g. --axis z --from-axis y fits U_y -> z).")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Write measured-vs-model step figures (PNG) into DIR.")
@recording_options
@json_option
def fit_dynamics(data, axis, model_path, n_zeros, n_poles, validate_paths, from_axis, plot_dir,
                 time_col, input_col, output_col, output_unit, sensor_gain_um_per_v, sample_time_s, as_json) -> None:
    """Fit D(s) (zeros, poles, D(0) = 1) and the static gain K to step recordings.

    DATA are one or more step recordings of the axis (several steps per file
    allowed; all files are fitted together).  The result goes to
    axes.<axis>.dynamics of MODEL.json, or to axes.<axis>.coupling.<from>.dynamics
    with --from-axis.
    """
    from piezo_ident.identify.dynamics import fit_axis_dynamics
    from piezo_ident.io.modelfile import update_model

    if plot_dir is not None:
        Path(plot_dir).mkdir(parents=True, exist_ok=True)   # an unusable folder fails before the fit, not after
    fit = fit_axis_dynamics(data, axis, model_path=model_path, from_axis=from_axis, n_zeros=n_zeros, n_poles=n_poles,
                            validate_paths=validate_paths, time_col=time_col, input_col=input_col,
                            output_col=output_col, output_unit=output_unit, sample_time_s=sample_time_s,
                            sensor_gain_um_per_v=sensor_gain_um_per_v)
    update_model(model_path, axis, "dynamics", fit.section, coupling_from=fit.from_axis)
    summary, text = dict(fit.summary), fit.text()
    if plot_dir is not None:
        from piezo_ident.report.dynamics import plot_step_fit

        stem = f"dynamics_{axis}" + (f"_from_{fit.from_axis}" if fit.from_axis else "")
        figures = plot_step_fit(fit.fitter, plot_dir, stem, validation=fit.validation_data)
        summary["figures"] = [str(f) for f in figures]
        text += "\n  figures: " + ", ".join(str(f) for f in figures)
    emit(summary, as_json, text + f"\n  wrote {fit.where} to {model_path}")
