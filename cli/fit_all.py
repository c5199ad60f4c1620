"""``piezo-ident fit-all``: every fit a recorded experiment plan supports, into one MODEL.json (docs/file-formats.md, the experiment plan)."""

from __future__ import annotations

import click

from .common import PiezoCommand, emit, json_option, writable_file, writable_folder


@click.command("fit-all", cls=PiezoCommand)
@click.argument("plan_dir", metavar="PLAN_DIR", type=click.Path())
@click.option("-o", "--output", "model_path", required=True, type=click.Path(dir_okay=False), callback=writable_file, metavar="MODEL.json",
              help="Model file to write (an existing one is merged: the fitted sections replace theirs).")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), callback=writable_folder, default=None, metavar="DIR",
              help="Write figures: the recorded signals of each input, every step fit and hysteresis fit.")
@click.option("--trust-units", is_flag=True,
              help="Fit recordings whose scale no piezo actuator has (each such fit is skipped otherwise, with a "
                   "sentence naming the likely unit mistake).")
@json_option
def fit_all(plan_dir, model_path, plot_dir, trust_units, as_json) -> None:
    """Fit every path from the recordings of an experiment plan (made by excite).

    \b
    Checks that each file is the one the plan wrote (same inputs, same
    length, the plan's sample time, the measured output of every axis),
    then fits in order:
    the dynamics of every path from the step trains (cross paths too weak
    to see are recorded as negligible), the hysteresis with those dynamics
    from the sweeps, validated on the held-out sweeps, and a broadband check
    of each D(s).  MODEL.json is written once, at the end.  A missing file
    skips the fits that need it.  Exit 1 when an input the plan drives ends
    without the hysteresis and dynamics of its own axis (the model is still
    written), 2 on bad input (nothing is written).
    """
    from piezo_ident.identify.fit_all import fit_plan

    say = (lambda line: None) if as_json else (lambda line: click.echo(line, err=True))
    fit = fit_plan(plan_dir, model_path, progress=say, trust_units=trust_units)
    figures = []
    if plot_dir is not None:
        from piezo_ident.report.experiment import plot_plan_fit

        figures = [str(p) for p in plot_plan_fit(fit, plot_dir)]
    summary = dict(fit.summary(), figures=figures)
    emit(summary, as_json, fit.text() + "".join(f"\nfigure {p}" for p in figures))
    if not fit.complete:
        click.get_current_context().exit(1)
