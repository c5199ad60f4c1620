"""``piezo-ident excite``: the experiments to record on the rig, written into PLAN_DIR (docs/file-formats.md, the experiment plan)."""

from __future__ import annotations

import click

from .common import PiezoCommand, emit, json_option, writable_folder


@click.command("excite", cls=PiezoCommand)
@click.option("-o", "--output", "plan_dir", required=True, type=click.Path(), callback=writable_folder, metavar="PLAN_DIR",
              help="New (or empty) directory for the experiment files and plan.json.")
@click.option("--sample-time", "sample_time_s", type=float, default=2e-4, show_default=True, metavar="T",
              help="Sample time of the rig in s.")
@click.option("--voltage-limits", "voltage_limits", type=float, nargs=2, default=(-10.0, 10.0), show_default=True,
              metavar="LO HI", help="Amplifier limits of every input in V (e.g. 0 100 for a unipolar stack).")
@click.option("--axes", "axes", default="y,z", show_default=True, metavar="NAME[,NAME...]",
              help="The device's axes, named as you like: x (a single stack), y,z (the paper's), x,y,z or "
                   "a1,a2,a3.  Each is driven in its own files, the others held at their operating voltage.")
@click.option("--format", "fmt", type=click.Choice(["csv", "csv.gz", "mat"]), default="csv", show_default=True,
              help="File format of the experiments.")
@click.option("--duration", default="default", show_default=True, metavar="short|default|long|SCALE",
              help="Rig time: short (x0.5), default (about 2 min), long (x2), or a scale factor 0.25 to 4.")
@click.option("--creep", is_flag=True, default=False,
              help="Add the step-hold record for creep (100 s for every axis at once; fit-all fits the creep).")
@json_option
def excite(plan_dir, sample_time_s, voltage_limits, axes, fmt, duration, creep, as_json) -> None:
    """Write the experiments to play on the rig (one file each, and plan.json).

    \b
    Per driven input: a step train (dynamics of the direct and the cross path),
    a small multisine (broadband dynamics), a slow sweep with nested reversals
    (hysteresis) and another held out for validation.  Every file has the
    columns t and u_<axis> of every axis (u_y, u_z by default; the idle
    inputs held at their operating voltage), starts and ends at rest there
    and stays within the limits.  Play each file from its first sample and
    write the measured outputs <axis> (µm; y and z) into it as more columns;
    then fit-all PLAN_DIR.
    """
    from piezo_ident.identify.plan import plan_summary, write_experiment_plan

    plan, files = write_experiment_plan(plan_dir, fmt=fmt, sample_time_s=sample_time_s,
                                        voltage_limits=tuple(voltage_limits), axes=axes, duration=duration,
                                        creep=creep)
    summary = dict(plan_summary(plan), plan_dir=str(plan_dir), format=fmt, files=[str(f) for f in files])
    lines = [f"{'file':26s} {'duration':>9s}  purpose"]
    for e in plan.experiments:
        lines.append(f"{e.file:26s} {e.duration_s:8.1f} s  {e.purpose}")
    ops = ", ".join(f"U_{ax} {v:g} V" for ax, v in plan.operating_voltage_v.items())
    lines.append(f"rig time {plan.total_duration_s:.0f} s ({plan.total_duration_s / 60:.1f} min) at a sample time of "
                 f"{plan.sample_time_s:g} s; rest at {ops} before each file")
    lines.append(f"wrote {len(files) - 1} experiment files and {files[-1]}")
    emit(summary, as_json, "\n".join(lines))
