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
                 time_col, input_col, output_col, output_unit, sensor_gain_um_per_v, sample_time_s,
                 as_json) -> None:
    """Fit D(s) (zeros, poles, D(0) = 1) and the static gain K to step recordings.

    DATA are one or more step recordings of the axis (several steps per file
    allowed; all files are fitted together).  The result goes to
    axes.<axis>.dynamics of MODEL.json, or to axes.<axis>.coupling.<from>.dynamics
    with --from-axis.
    """
    from piezo_ident.identify.dynamics_fit import fit_step_dynamics
    from piezo_ident.io.modelfile import load_model, update_model
    from piezo_ident.io.recording import load_axis_data

    coupling = from_axis is not None and from_axis != axis
    kw = dict(from_axis=from_axis if coupling else None, input_col=input_col, output_col=output_col,
              time_col=time_col, output_unit=output_unit, sample_time_s=sample_time_s,
              sensor_gain_um_per_v=sensor_gain_um_per_v)
    records = [load_axis_data(p, axis, **kw) for p in data]
    validation = [load_axis_data(p, axis, **kw) for p in validate_paths] or None
    if Path(model_path).exists():
        load_model(model_path)  # refuse a foreign file before fitting, not after
    if plot_dir is not None:
        Path(plot_dir).mkdir(parents=True, exist_ok=True)
    result = fit_step_dynamics(records, n_zeros=n_zeros, n_poles=n_poles, coupling=coupling, validate=validation)
    update_model(model_path, axis, "dynamics", result.section, coupling_from=from_axis if coupling else None)
    summary = dict(result.summary, model=str(model_path), axis=axis, from_axis=from_axis if coupling else None)
    text = result.text()
    if plot_dir is not None:
        from piezo_ident.report.dynamics import plot_step_fit

        stem = f"dynamics_{axis}" + (f"_from_{from_axis}" if coupling else "")
        figures = plot_step_fit(result.fitter, plot_dir, stem, validation=validation)
        summary["figures"] = [str(f) for f in figures]
        text += "\n  figures: " + ", ".join(str(f) for f in figures)
    where = f"axes.{axis}.coupling.{from_axis}.dynamics" if coupling else f"axes.{axis}.dynamics"
    emit(summary, as_json, text + f"\n  wrote {where} to {model_path}")
