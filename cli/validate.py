"""`piezo-ident validate`: the closed loop on the coupled nonlinear plant of MODEL.json."""

from __future__ import annotations

import click

from .common import PiezoCommand, json_option, say, writable_folder


def _steps(values, axes) -> dict | None:
    """``--steps`` as ``{axis: [sizes]}``: 'A,B' for every axis, 'axis=A,B' for one."""
    if not values:
        return None
    out: dict = {}
    for text in values:
        axis, _, sizes = text.rpartition("=")
        try:
            nums = [float(x) for x in sizes.split(",") if x.strip()]
        except ValueError:
            raise click.BadParameter(f"{text!r} is not a list of step sizes in µm like 0.5,5,23 or y=0.5,5",
                                     param_hint="--steps") from None
        if not nums:
            raise click.BadParameter(f"{text!r} names no step size", param_hint="--steps")
        for ax in ([axis.strip()] if axis else axes):
            out.setdefault(ax, []).extend(nums)
    return out


def _write_scans(controller, model, kind, frequency_hz, amplitude_um, folder, resample) -> list:
    """``--scan-out``: one prefiltered period per axis into ``folder``, written together (all or none)."""
    from piezo_ident.io.files import write_files_atomic
    from piezo_ident.simulate.tracking import prefiltered_scans, scan_file_text
    from piezo_ident.simulate.validate import build_plant

    plant = build_plant(model, float(controller.sample_time_s), resample=resample, axes=tuple(controller.axes))
    scans = prefiltered_scans(controller, plant, kind, frequency_hz, amplitude_um)
    files = {f"scan_{ax}.csv": scan_file_text(ax, sc) for ax, sc in scans.items()}
    write_files_atomic(files, folder)
    from pathlib import Path

    return [{"axis": ax, "path": str(Path(folder) / f"scan_{ax}.csv"), "frequency_hz": sc["frequency_hz"]}
            for ax, sc in scans.items()]


@click.command("validate", cls=PiezoCommand)
@click.argument("controller_path", metavar="CONTROLLER.json", type=click.Path(dir_okay=False))
@click.option("--model", "model_path", required=True, metavar="MODEL.json", type=click.Path(dir_okay=False),
              help="The model whose coupled plant (hysteresis, dynamics, coupling, sensor) is simulated.")
@click.option("--report", "report_dir", default=None, metavar="DIR", type=click.Path(file_okay=False), callback=writable_folder,
              help="Write figures like paper fig. 9/10 and validation.md into DIR.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0), help="Seed of the sensor noise (0 or more).")
@click.option("--settling-time", "settling_time_s", type=float, default=None, metavar="S",
              help="Settling-time spec in s (default: the one written in the controller).")
@click.option("--settling-band", type=float, default=None, metavar="FRACTION",
              help="Band of the spec, e.g. 0.05 (default: the controller's, else 0.05).")
@click.option("--resample", is_flag=True,
              help="Accept a model fitted at another sample time (D(s) is re-sampled at the controller's).")
@click.option("--steps", "steps", multiple=True, metavar="SIZES",
              help="Steps from rest to validate, in µm: '0.5,5,23' on every axis, or 'y=0.5,5' on one axis "
                   "(repeat the option for others); judged like the paper's steps.")
@click.option("--reference", "reference_path", default=None, metavar="FILE", type=click.Path(dir_okay=False),
              help="A reference to run: columns t (s) and r_<axis> (µm from rest); the tracking error RMS and "
                   "max, and for a periodic reference its amplitude ratio and phase lag.")
@click.option("--scan", type=click.Choice(["triangle", "sine"]), default=None,
              help="A raster scan on each axis in turn (the others at rest), measured with the compensator "
                   "and without it.")
@click.option("--frequency", "frequency_hz", type=float, default=None, metavar="F",
              help="Frequency of --scan in Hz.")
@click.option("--amplitude", "amplitude_um", type=float, default=None, metavar="A",
              help="Amplitude of --scan in µm about rest (default: 40 % of each axis's range, a scan over 80 %).")
@click.option("--scan-out", "scan_dir", default=None, metavar="DIR", type=click.Path(file_okay=False),
              callback=writable_folder,
              help="With --scan: write DIR/scan_<axis>.csv per axis, one period of the scan prefiltered for the "
                   "loop (columns t, r_<axis> to play period after period, scan_<axis>).")
@json_option
def validate(controller_path, model_path, report_dir, seed, settling_time_s, settling_band, resample,
             steps, reference_path, scan, frequency_hz, amplitude_um, scan_dir, as_json) -> None:
    """Simulate the closed loop on the coupled nonlinear plant and report the metrics.

    Runs the paper's experiments (section IV-D): a 23 µm step on y, an 11 µm
    step on z, a series of steps on both axes and step output disturbances,
    with the six-line loop of docs/realtime-loop.md on both axes against the plant of
    MODEL.json (coupling paths, sensor noise, quantisation, voltage limits).
    Exits 1 when a step settles more than 10 % slower than the spec.
    """
    import numpy as np

    from piezo_ident.control.controller import load_controller
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.simulate.validate import format_table, format_tracking, validate_controller

    controller = load_controller(controller_path)
    model = load_model(model_path)
    steps_um = _steps(steps, list(controller.axes))
    if scan is None and (frequency_hz is not None or amplitude_um is not None):
        raise click.UsageError("--frequency and --amplitude go with --scan triangle|sine")
    if scan is not None and frequency_hz is None:
        raise click.UsageError("--scan needs --frequency F (Hz)")
    if scan_dir is not None and scan is None:
        raise click.UsageError("--scan-out goes with --scan triangle|sine --frequency F")
    scan_spec = None if scan is None else {"kind": scan, "frequency_hz": frequency_hz, "amplitude_um": amplitude_um}
    reference = None
    if reference_path is not None:
        from piezo_ident.simulate.tracking import read_reference

        reference = read_reference(reference_path, list(controller.axes), float(controller.sample_time_s))
    result = validate_controller(controller, model, rng=np.random.default_rng(seed), settling_time_s=settling_time_s,
                                 settling_band=settling_band, resample=resample, steps_um=steps_um,
                                 reference=reference, scan=scan_spec)
    summary = result.to_dict()
    if scan_dir is not None:
        summary["scan_files"] = _write_scans(controller, model, scan, frequency_hz, amplitude_um, scan_dir, resample)
    if report_dir is not None:
        from piezo_ident.report.validation import write_validation_report

        written = write_validation_report(result, report_dir, controller_path=str(controller_path),
                                          model_path=str(model_path))
        summary["report"] = {"markdown": str(written["markdown"]), "figures": [str(f) for f in written["figures"]]}
    if as_json:
        from .common import emit

        emit(summary, True)
    else:
        verdict = "PASSED" if result.passed else "MISSED THE SPEC"
        lines = [f"validate {controller_path} on {model_path}: {verdict} "
                 f"(spec {result.settling_time_s * 1e3:.3g} ms in the ±{result.settling_band:.0%} band, "
                 f"tolerance {result.tolerance:.0%}; coupling paths: "
                 f"{', '.join(summary['coupling_paths']) or 'none'})",
                 format_table(result)] + format_tracking(result)
        lines += [f"  - {r}" for r in result.reasons]
        if report_dir is not None:
            lines.append(f"report: {summary['report']['markdown']}")
        for f in summary.get("scan_files", []):
            lines.append(f"wrote {f['path']} (one period, {f['frequency_hz']:.6g} Hz: play r_{f['axis']} as the "
                         f"loop's reference)")
        say("\n".join(lines))
    if not result.passed:
        raise SystemExit(1)
