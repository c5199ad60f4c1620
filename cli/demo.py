"""`piezo-ident demo`: the whole workflow (excite, simulate-plan, fit-all, synth-imc, validate, export) on the embedded device."""

from __future__ import annotations

import time

import click

from .common import PiezoCommand, emit, json_option, say, writable_folder


@click.command("demo", cls=PiezoCommand)
@click.option("-o", "--out", "out_dir", default="piezo-ident-demo", show_default=True, type=click.Path(file_okay=False), callback=writable_folder,
              metavar="DIR", help="Where model.json, controller.json and the report go.")
@click.option("--dataset", "dataset_dir", default=None, type=click.Path(file_okay=False, exists=True), metavar="DIR",
              help="A recorded plan (plan.json and its files with y and z), e.g. datasets/paper-cantilever or your "
                   "own; default: the default plan, played on the embedded simulated device.")
@click.option("--settling-time", "settling_time_s", type=float, default=0.02, show_default=True, metavar="S",
              help="Closed-loop settling-time spec in s (5 % band).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the sensor noise in the simulations (0 or more).")
@click.option("--no-report", is_flag=True, help="Skip the figures and the report page.")
@json_option
def demo(out_dir: str, dataset_dir: str | None, settling_time_s: float, seed: int, no_report: bool,
         as_json: bool) -> None:
    """Run the whole workflow on the embedded simulated device.

    excite (the default experiment plan, into DIR/plan), simulate-plan (played
    on the device of datasets/paper-cantilever/truth.json: the embedded
    dataset's recordings), fit-all (every path: both axes and the coupling),
    synth-imc (the full design with cross terms that cancel the coupling; for
    comparison the same without them and the paper's static one), validate
    (on the identified model and on the device), export (C and MATLAB,
    DIR/export), and writes model.json, controller.json and a report
    (report.html, report.md, figures/) into DIR.  Then the same chain on the
    second embedded device, a resonant flexure stage (datasets/resonant-stage:
    broadband records and frequency responses, a 5 ms spec), into
    DIR/resonant-stage.  Exit 1 when a full design misses its spec.
    """
    import tempfile
    from pathlib import Path

    from piezo_ident.io.files import write_json_atomic
    from piezo_ident.pipeline import run_demo
    from piezo_ident.report.common import format_ms
    from piezo_ident.simulate.dataset import default_dataset_dir
    from piezo_ident.simulate.plant import paper_cantilever

    t0 = time.perf_counter()
    progress = (lambda line: None) if as_json else (
        lambda line: say(f"[{time.perf_counter() - t0:5.1f} s] {line}"))
    out = Path(out_dir)
    with tempfile.TemporaryDirectory(prefix="piezo-ident-demo-") as tmp:
        data = Path(dataset_dir) if dataset_dir else None
        embedded = default_dataset_dir()
        truth = (data or embedded or Path(tmp)) / "truth.json"
        if not truth.exists() and data is None:
            # no source checkout: the embedded device is the same plant, written as a model file
            write_json_atomic(truth, paper_cantilever().to_model())
        # the second embedded device's chain runs beside the cantilever's (on a second core)
        res, stage = run_demo(data, out, settling_time_s=settling_time_s, seed=seed, report=not no_report,
                              device_model=truth if truth.exists() else None, progress=progress)
    summary = {
        "passed": res.passed,
        "model": str(res.model_path), "controller": str(res.controller_path),
        "static_controller": str(res.static_controller_path),
        "decentralised_controller": str(res.decentralised_controller_path),
        "plan": str(res.plan_dir), "export": [str(p) for p in res.exported],
        "plan_fit": res.plan_fit.summary(),
        "report": str(res.report.get("html")) if res.report else None,
        "validation": {name: v.to_dict()["axes"] for name, v in res.validation.items()},
        "seconds": time.perf_counter() - t0,
    }
    summary["resonant_stage"] = stage.summary()
    lines = ["", f"{'run':24s} {'axis':4s} {'settling':>10s} {'static error':>13s} {'coupling':>9s}  spec"]
    for name, val in res.validation.items():
        for ax, s in val.axes.items():
            lines.append(f"{name:24s} {ax:4s} {format_ms(s.settling_time_s):>10s} {s.static_error_um * 1e3:+10.1f} nm "
                         f"{100 * s.coupling_peak_ratio:8.2f} %  {'met' if val.passed else 'MISSED'}")
    lines += stage.table_lines()
    lines.append(f"\nwrote {res.model_path}, {res.controller_path}, {res.out_dir / 'export'}"
                 + (f", {res.report['html']}" if res.report else "")
                 + f" in {time.perf_counter() - t0:.1f} s")
    emit(summary, as_json, "\n".join(lines))
    if not (res.passed and stage.passed):
        click.get_current_context().exit(1)
