"""`piezo-ident demo`: the whole chain on the embedded dataset."""

from __future__ import annotations

import time

import click

from .common import emit, json_option


@click.command("demo")
@click.option("--out", "out_dir", default="piezo-ident-demo", show_default=True, type=click.Path(file_okay=False),
              metavar="DIR", help="Where model.json, controller.json and the report go.")
@click.option("--dataset", "dataset_dir", default=None, type=click.Path(file_okay=False, exists=True), metavar="DIR",
              help="A dataset folder laid out like datasets/paper-cantilever (default: the embedded one).")
@click.option("--settling-time", "settling_time_s", type=float, default=0.02, show_default=True, metavar="S",
              help="Closed-loop settling-time spec in s (5 % band).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the sensor noise in the simulations.")
@click.option("--no-report", is_flag=True, help="Skip the figures and the report page.")
@json_option
def demo(out_dir: str, dataset_dir: str | None, settling_time_s: float, seed: int, no_report: bool,
         as_json: bool) -> None:
    """Run the whole pipeline on the embedded dataset.

    Fits both axes (hysteresis with its inverse, dynamics, coupling),
    synthesises the IMC controller (the full design with cross terms that
    cancel the coupling; for comparison the same without them and the paper's
    static one), validates them in closed loop on the identified model and on
    the simulated device, and writes model.json, controller.json and a report
    (report.html, report.md, figures/) into DIR.  Then the same chain on the
    second embedded device, a resonant flexure stage (datasets/resonant-stage:
    broadband records and frequency responses, a 5 ms spec), into
    DIR/resonant-stage.  Exit 1 when a full design misses its spec.
    """
    from pathlib import Path

    from piezo_ident.simulate.dataset import default_dataset_dir, make_paper_dataset
    from piezo_ident.pipeline import run_pipeline
    from piezo_ident.report.common import format_ms

    t0 = time.perf_counter()
    say = (lambda line: None) if as_json else (
        lambda line: click.echo(f"[{time.perf_counter() - t0:5.1f} s] {line}"))
    out = Path(out_dir)
    data = Path(dataset_dir) if dataset_dir else default_dataset_dir()
    if data is None:
        data = out / "dataset"
        say(f"no source checkout here: regenerating the embedded dataset into {data} (seed 2011)")
        make_paper_dataset(data)
    else:
        say(f"dataset {data}")
    truth = data / "truth.json"
    res = run_pipeline(data, out, settling_time_s=settling_time_s, seed=seed, report=not no_report,
                       device_model=truth if truth.exists() else None, progress=say)
    from piezo_ident.pipeline_stage import run_demo_stage

    stage = run_demo_stage(out, seed=seed, report=not no_report, progress=say)   # the second embedded device
    summary = {
        "passed": res.passed,
        "model": str(res.model_path), "controller": str(res.controller_path),
        "static_controller": str(res.static_controller_path),
        "decentralised_controller": str(res.decentralised_controller_path),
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
    lines.append(f"\nwrote {res.model_path}, {res.controller_path}"
                 + (f", {res.report['html']}" if res.report else "")
                 + f" in {time.perf_counter() - t0:.1f} s")
    emit(summary, as_json, "\n".join(lines))
    if not (res.passed and stage.passed):
        click.get_current_context().exit(1)
