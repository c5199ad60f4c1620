"""The whole chain in one short function: recordings -> model -> controller -> verified closed loop.

:func:`run_pipeline` is exactly what a user does by hand with the four commands
(the README shows both); ``piezo-ident demo`` calls it on the embedded dataset::

    fit-dynamics   step_<ax>_10V        --axis <ax>                  (D(s), K, sensor noise)
    fit-hysteresis sine_<ax>_10V        --axis <ax> --validate sine_<ax>_5V   (dynamics accounted for)
    fit-dynamics   step_<in>_10V        --axis <out> --from-axis <in>        (coupling paths)
    fit-hysteresis sine_<in>_10V        --axis <out> --from-axis <in>
    synth-imc      model.json --settling-time 0.02                  (2x2 IMC: cross terms cancel the coupling)
    synth-imc      model.json --settling-time 0.02 --decouple off   (decentralised, for comparison)
    synth-imc      model.json --settling-time 0.02 --design static --decouple off   (the paper's C = F/K)
    validate       controller.json --model model.json
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

AXES = ("y", "z")
CROSS = (("y", "z"), ("z", "y"))  # (input axis, output axis)


@dataclass
class PipelineResult:
    """What :func:`run_pipeline` produced: files, fits, designs and validations."""

    out_dir: Path
    model_path: Path
    controller_path: Path
    static_controller_path: Path
    decentralised_controller_path: Path
    model: dict
    dynamics_fits: dict = field(default_factory=dict)      # {(in, out): AxisDynamicsFit}
    hysteresis_fits: dict = field(default_factory=dict)    # {(in, out): AxisHysteresisFit}
    synthesis: dict = field(default_factory=dict)          # {'full'|'decentralised'|'static': SynthesisResult}
    validation: dict = field(default_factory=dict)         # {name: ValidationResult}
    report: dict = field(default_factory=dict)

    def rebase(self, out_dir: Path) -> None:
        """Point the paths at ``out_dir`` after the staged files were moved there."""
        old = self.out_dir
        self.out_dir = out_dir
        for name in ("model_path", "controller_path", "static_controller_path", "decentralised_controller_path"):
            setattr(self, name, out_dir / getattr(self, name).relative_to(old))
        for key, value in list(self.report.items()):
            if isinstance(value, Path):
                self.report[key] = out_dir / value.relative_to(old)
            elif isinstance(value, list):
                self.report[key] = [out_dir / Path(v).relative_to(old) for v in value]

    @property
    def passed(self) -> bool:
        """True when the full design meets the spec on the identified model."""
        return bool(self.validation["full"].passed)


def _files(dataset_dir: Path) -> dict:
    names = {f"sine_{ax}_{a}V": dataset_dir / f"sine_{ax}_{a}V.csv.gz" for ax in AXES for a in (10, 5)}
    names.update({f"step_{ax}": dataset_dir / f"step_{ax}_10V.csv.gz" for ax in AXES})
    missing = [str(p) for p in names.values() if not p.exists()]
    if missing:
        from piezo_ident.errors import InputError

        raise InputError(f"the dataset folder {dataset_dir} lacks {', '.join(missing)}")
    return names


def run_pipeline(dataset_dir: str | Path, out_dir: str | Path, *, settling_time_s: float = 0.02,
                 settling_band: float = 0.05, seed: int = 0, device_model: str | Path | None = None,
                 report: bool = True, progress: Callable[[str], None] | None = None) -> PipelineResult:
    """Fit both axes and the coupling, synthesise the IMC (2x2, decentralised, static), validate, report.

    Parameters
    ----------
    dataset_dir : path-like
        A folder laid out like ``datasets/paper-cantilever`` (``sine_<axis>_{10,5}V.csv.gz``,
        ``step_<axis>_10V.csv.gz``).
    out_dir : path-like
        Where ``model.json``, ``controller.json`` (the full design; with cross terms cancelling the coupling
        when the model has coupling paths), ``controller_decentralised.json`` (the same without cross terms),
        ``controller_static.json`` (the paper's static design, decentralised) and the report go.
    settling_time_s, settling_band : float
        The closed-loop spec (paper: 20 ms, 5 % band).
    seed : int
        Seed of the sensor noise in the closed-loop simulations.
    device_model : path-like, optional
        The true plant (``truth.json`` of a simulated dataset): the controller is also
        validated on it, as it would be on the real device.
    report : bool
        Write the report (figures, ``report.md``, ``report.html``) into ``out_dir``.
    progress : callable, optional
        Called with one line per stage.

    Returns
    -------
    PipelineResult
    """
    from piezo_ident.errors import InputError
    from piezo_ident.control.imc import check_spec
    from piezo_ident.io.files import staged_directory

    say = progress or (lambda line: None)
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    files = _files(dataset_dir)
    check_spec(settling_time_s, _sample_time(files), settling_band)  # before minutes of fitting, not after
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"cannot write into {out_dir}: it is a file, not a directory")
    # Everything is made in a staging folder and moved into place at the end: a run that fails
    # leaves the previous model, controllers and report as they were (and no new folder).
    with staged_directory(out_dir) as staging:
        res = _run(staging, files, settling_time_s, settling_band, seed, device_model, report, say)
    res.rebase(out_dir)
    if res.report:
        say(f"report: {res.report['html']}")
    return res


def _sample_time(files: dict) -> float:
    from piezo_ident.io.recording import read_recording

    return read_recording(files["step_y"]).sample_time_s


def _run(out_dir: Path, files: dict, settling_time_s: float, settling_band: float, seed: int,
         device_model, report: bool, say) -> PipelineResult:
    from piezo_ident.control.controller import save_controller
    from piezo_ident.identify.dynamics import fit_axis_dynamics
    from piezo_ident.identify.hysteresis.from_files import fit_axis_hysteresis
    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.io.modelfile import load_model, update_model
    from piezo_ident.report.common import format_ms
    from piezo_ident.simulate.validate import validate_controller

    model_path = out_dir / "model.json"
    res = PipelineResult(out_dir, model_path, out_dir / "controller.json", out_dir / "controller_static.json",
                         out_dir / "controller_decentralised.json", {})

    for ax in AXES:
        fit = fit_axis_dynamics(files[f"step_{ax}"], ax, model_path=model_path)
        update_model(model_path, ax, "dynamics", fit.section)
        res.dynamics_fits[(ax, ax)] = fit
        d = fit.fitter.dynamics_
        say(f"fit-dynamics   {ax}: fit {fit.fitter.metrics_.fit_percent:.2f} %, poles "
            f"{', '.join(f'{p.real:.0f}' for p in d.poles)} rad/s, zeros "
            f"{', '.join(_root(z) for z in d.zeros)}, K = {fit.fitter.static_gain_:.3f} µm/V")
    for ax in AXES:
        fit = fit_axis_hysteresis(files[f"sine_{ax}_10V"], ax, model_path=model_path,
                                  validate_path=files[f"sine_{ax}_5V"])
        update_model(model_path, ax, "hysteresis", fit.section)
        res.hysteresis_fits[(ax, ax)] = fit
        m, v = fit.fitter.metrics_, fit.section.get("validation", {})
        say(f"fit-hysteresis {ax}: {fit.fitter.model_.n_operators} operators, RMS {m.rms_error_um * 1e3:.0f} nm "
            f"({m.rms_error_pct:.2f} % of range; straight line {m.line_rms_error_pct:.1f} %), held-out 5 V RMS "
            f"{v.get('rms_error_um', float('nan')) * 1e3:.0f} nm")
    for i, o in CROSS:
        dfit = fit_axis_dynamics(files[f"step_{i}"], o, model_path=model_path, from_axis=i)
        update_model(model_path, o, "dynamics", dfit.section, coupling_from=i)
        hfit = fit_axis_hysteresis(files[f"sine_{i}_10V"], o, model_path=model_path, from_axis=i,
                                   validate_path=files[f"sine_{i}_5V"])
        update_model(model_path, o, "hysteresis", hfit.section, coupling_from=i)
        res.dynamics_fits[(i, o)], res.hysteresis_fits[(i, o)] = dfit, hfit
        say(f"coupling  U_{i} -> {o}: {hfit.fitter.metrics_.output_range_um / 2:.2f} µm at 10 V, hysteresis RMS "
            f"{hfit.fitter.metrics_.rms_error_um * 1e3:.0f} nm, step fit {dfit.fitter.metrics_.fit_percent:.1f} % "
            f"(orders {dfit.section['orders']})")
    res.model = load_model(model_path)

    # the main controller cancels the coupling (2x2 IMC) when the model has coupling paths; the decentralised
    # one is the same design without cross terms, the static one the paper's C = F/K (decentralised, as the paper)
    runs = (("full", "full", "auto", res.controller_path),
            ("decentralised", "full", "off", res.decentralised_controller_path),
            ("static", "static", "off", res.static_controller_path))
    for name, design, decouple, path in runs:
        syn = synthesize_controller(res.model, settling_time_s, design=design, settling_band=settling_band,
                                    decouple=decouple)
        save_controller(syn.controller, path)
        res.synthesis[name] = syn
        nominal = ", ".join(f"{ax} {format_ms(d.nominal.settling_time_s)}" for ax, d in syn.designs.items())
        coupling = "" if syn.coupling is None else ", predicted coupling " + ", ".join(
            f"{ax} step {100 * p:.2f} %" for ax, p in syn.coupling.predicted.items())
        say(f"synth-imc {name:13s}: nominal settling {nominal} (spec {settling_time_s * 1e3:g} ms){coupling}"
            + ("" if syn.meets_spec else " -> misses the spec"))

    targets = [("full", res.synthesis["full"].controller, res.model),
               ("decentralised", res.synthesis["decentralised"].controller, res.model),
               ("static", res.synthesis["static"].controller, res.model)]
    if device_model is not None:
        device = load_model(device_model)
        targets += [("full on device", res.synthesis["full"].controller, device),
                    ("decentralised on device", res.synthesis["decentralised"].controller, device)]
    for name, ctrl, plant_model in targets:
        val = validate_controller(ctrl, plant_model, rng=np.random.default_rng(seed))
        res.validation[name] = val
        cells = ", ".join(f"{ax} {format_ms(s.settling_time_s)} / err {s.static_error_um * 1e3:.0f} nm / "
                          f"coupling {100 * s.coupling_peak_ratio:.2f} %" for ax, s in val.axes.items())
        say(f"validate {name:23s}: {'PASSED' if val.passed else 'MISSED'} ({cells})")

    if report:
        from piezo_ident.report.demo import write_demo_report

        res.report = write_demo_report(res, files, device_model=device_model)
    return res


def _root(z: complex) -> str:
    return f"{z.real:.0f}" if abs(z.imag) < 1e-9 else f"{z.real:.0f}{z.imag:+.0f}j"
