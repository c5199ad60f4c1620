"""The chain on the second embedded device, a resonant flexure stage: broadband record and FRF -> IMC at 5 ms.

:func:`run_resonant_stage` is what a user does by hand with the commands on ``datasets/resonant-stage``
(``piezo-ident demo`` runs it after the paper cantilever's chain)::

    fit-dynamics   broadband_<ax>.csv.gz --axis <ax> -o model.json                     (D(s), delay, K)
    fit-dynamics   frf_<ax>.csv --axis <ax> --sample-time 1e-4 -o model_frf.json        (the same from the FRF)
    fit-hysteresis sine_<ax>_10V.csv.gz --axis <ax> -o model.json --validate sine_<ax>_5V.csv.gz
    synth-imc      model.json --settling-time 0.005 -o controller.json                  (modes: cancel/notch/keep)
    validate       controller.json --model truth.json                                   (on the true device)
    export         controller.json --format c -o export/   (and --format matlab)

The chain validates with steps of ``STEP_UM`` (8 µm, two thirds of each range); the ``validate`` command
takes the paper's 23 and 11 µm capped at 80 % of each axis's range (10.5 and 9.5 µm here) and passes too.
The FRF model gets the hysteresis fitted with the broadband D(s) (``model_frf.json``: the same file with the
FRF's dynamics) and its own controller, validated on the true device too; the faster specs of
``SURVEY_SPECS_S`` are designed on the broadband model to show where the design stops being robust or
within the voltage limits.

Why 5 ms: the fastest of 1-2-5 ms at which a full-range step of both axes stays within the ±10 V limits
(at 3 ms the y axis would need 10.6 V for its full range; synth-imc then caps the steps), about four periods
of the slower mode and twenty of the delay.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

AXES = ("y", "z")
#: the demo's folder of this device's outputs (inside the demo's folder)
STAGE_DIR = "resonant-stage"
SPEC_S = 0.005
#: validation steps: about two thirds of each axis's range (13.1 and 11.8 µm at 10 V)
STEP_UM = {"y": 8.0, "z": 8.0}
#: each step of the validation is followed for this many spec lengths (the default 0.1 s is 20 of them at 5 ms)
SEGMENT_SPECS = 10
#: the faster specs designed on the model for the report (robust? which treatment? largest step within limits?)
SURVEY_SPECS_S = (0.003, 0.002, 0.0015, 0.001)
KINDS = ("broadband", "frf")


@dataclass
class StageResult:
    """What :func:`run_resonant_stage` produced.

    ``dynamics_fits[(kind, axis)]`` are the :class:`~piezo_ident.identify.dynamics.AxisDynamicsFit` of each
    kind (``'broadband'``, ``'frf'``); ``synthesis[kind]`` and ``validation[kind]`` the controller designed on
    that kind's model and its validation on the true device; ``survey`` one row per faster spec and axis;
    ``seconds`` the time of each step of the chain.
    """

    out_dir: Path
    dataset_dir: Path
    settling_time_s: float
    model_paths: dict = field(default_factory=dict)           # {kind: Path}
    controller_paths: dict = field(default_factory=dict)      # {kind: Path}
    dynamics_fits: dict = field(default_factory=dict)
    hysteresis_fits: dict = field(default_factory=dict)       # {axis: AxisHysteresisFit}
    synthesis: dict = field(default_factory=dict)
    validation: dict = field(default_factory=dict)
    survey: list = field(default_factory=list)
    exported: list = field(default_factory=list)
    report: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)

    def rebase(self, out_dir: Path) -> None:
        """Point the paths at ``out_dir`` after the staged files were moved there."""
        old, self.out_dir = self.out_dir, out_dir

        def move(p):
            return out_dir / Path(p).relative_to(old)

        self.model_paths = {k: move(p) for k, p in self.model_paths.items()}
        self.controller_paths = {k: move(p) for k, p in self.controller_paths.items()}
        self.exported = [move(p) for p in self.exported]
        self.report = {k: ([move(v) for v in val] if isinstance(val, list) else move(val))
                       for k, val in self.report.items()}

    @property
    def passed(self) -> bool:
        """True when the broadband model's controller meets the spec on the true device."""
        return bool(self.validation["broadband"].passed)

    def summary(self) -> dict:
        """JSON-ready headline numbers (the demo's ``--json``)."""
        from piezo_ident.simulate.stage_dataset import identification_errors

        out = {"passed": self.passed, "settling_time_s": self.settling_time_s,
               "report": str(self.report.get("html")) if self.report else None,
               "validation": {k: v.to_dict()["axes"] for k, v in self.validation.items()},
               "identification": identification_errors(self.dynamics_fits), "seconds": dict(self.seconds)}
        return out


    def table_lines(self) -> list[str]:
        """The demo's lines for this device: per controller and axis the settling, overshoot and static error."""
        from piezo_ident.report.common import format_ms

        lines = ["", f"resonant stage, {self.settling_time_s * 1e3:g} ms spec, on the true device "
                     f"({STAGE_DIR}/):",
                 f"{'controller from':24s} {'axis':4s} {'settling':>10s} {'overshoot':>10s} {'static error':>13s}  spec"]
        for kind, val in self.validation.items():
            for ax, a in val.axes.items():
                lines.append(f"{kind + ' model':24s} {ax:4s} {format_ms(a.settling_time_s):>10s} "
                             f"{a.overshoot_pct:8.2f} % {a.static_error_um * 1e3:+10.2f} nm  "
                             f"{'met' if val.passed else 'MISSED'}")
        lines.append(f"(the second device's chain took {self.seconds.get('total', sum(self.seconds.values())):.1f} s)")
        return lines


def run_demo_stage(out_dir: str | Path, *, seed: int = 0, report: bool = True,
                   progress: Callable[[str], None] | None = None) -> StageResult:
    """The demo's second device: :func:`run_resonant_stage` on the embedded dataset into ``out_dir/resonant-stage``.

    The dataset is ``datasets/resonant-stage`` of a source checkout, else regenerated (seed 2718, a few
    seconds) into ``out_dir/resonant-stage/dataset``.  ``seconds['total']`` of the result is the time it took.
    """
    from piezo_ident.simulate.stage_dataset import DEFAULT_SEED, default_stage_dir, make_stage_dataset

    t0 = time.perf_counter()
    say = progress or (lambda line: None)
    out = Path(out_dir) / STAGE_DIR
    data = default_stage_dir()
    if data is None:
        data = out / "dataset"
        say(f"no source checkout here: regenerating the resonant stage's dataset into {data} (seed {DEFAULT_SEED})")
        make_stage_dataset(data)
    say(f"second device: the resonant stage, dataset {data}")
    res = run_resonant_stage(data, out, seed=seed, report=report, progress=say)
    res.seconds["total"] = time.perf_counter() - t0
    if res.report:
        say(f"report: {res.report['html']}")
    return res


def _files(dataset_dir: Path) -> dict:
    from piezo_ident.errors import InputError

    names = {f"{kind}_{ax}": dataset_dir / (f"broadband_{ax}.csv.gz" if kind == "broadband" else f"frf_{ax}.csv")
             for kind in KINDS for ax in AXES}
    names.update({f"sine_{ax}_{a}V": dataset_dir / f"sine_{ax}_{a}V.csv.gz" for ax in AXES for a in (10, 5)})
    names["truth"] = dataset_dir / "truth.json"
    missing = [p.name for p in names.values() if not p.exists()]
    if missing:
        raise InputError(f"the dataset folder {dataset_dir} lacks {', '.join(missing)}")
    return names


def run_resonant_stage(dataset_dir: str | Path, out_dir: str | Path, *, settling_time_s: float = SPEC_S,
                       seed: int = 0, report: bool = True,
                       progress: Callable[[str], None] | None = None) -> StageResult:
    """Identify the resonant stage from its broadband records and FRFs, control it at a fast spec, validate it
    on the true device, export and report (module docstring).

    Parameters
    ----------
    dataset_dir : path-like
        A folder laid out like ``datasets/resonant-stage`` (``broadband_<ax>.csv.gz``, ``frf_<ax>.csv``,
        ``sine_<ax>_{10,5}V.csv.gz``, ``truth.json``).
    out_dir : path-like
        Where ``model.json``, ``model_frf.json``, ``controller.json``, ``controller_frf.json``, ``export/`` and
        the report go (made in a staging folder and moved into place at the end: a failed run leaves the
        previous ones as they were).
    settling_time_s : float
        The closed-loop spec (5 % band); 5 ms by default.
    seed : int
        Seed of the sensor noise in the closed-loop simulations.
    report : bool
        Write the figures, ``report.md`` and ``report.html``.
    progress : callable, optional
        Called with one line per step.

    Returns
    -------
    StageResult

    Raises
    ------
    InputError
        A dataset file missing or unreadable, a spec that cannot be simulated, an output folder that is a file.
    """
    from piezo_ident.control.imc import check_spec
    from piezo_ident.errors import InputError
    from piezo_ident.io.files import staged_directory
    from piezo_ident.simulate.stage_dataset import SAMPLE_TIME_S

    say = progress or (lambda line: None)
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    files = _files(dataset_dir)
    check_spec(settling_time_s, SAMPLE_TIME_S, 0.05)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"cannot write into {out_dir}: it is a file, not a directory")
    with staged_directory(out_dir) as staging:
        res = StageResult(staging, dataset_dir, float(settling_time_s))
        _identify(res, files, say)
        _control(res, files, seed, say)
        if report:
            t0 = time.perf_counter()
            from piezo_ident.report.stage import write_stage_report

            res.report = write_stage_report(res, files)
            res.seconds["report"] = time.perf_counter() - t0
    res.rebase(out_dir)
    return res


def _identify(res: StageResult, files: dict, say) -> None:
    from piezo_ident.identify.dynamics import fit_axis_dynamics
    from piezo_ident.identify.hysteresis.from_files import fit_axis_hysteresis
    from piezo_ident.io.files import read_json, write_json_atomic
    from piezo_ident.io.modelfile import update_model
    from piezo_ident.simulate.stage_dataset import SAMPLE_TIME_S

    out = res.out_dir
    res.model_paths = {"broadband": out / "model.json", "frf": out / "model_frf.json"}
    t0 = time.perf_counter()
    for kind in KINDS:
        path = res.model_paths[kind]
        for ax in AXES:
            # the FRF was measured on the sampled rig: its sample time says so (compared as the ZOH model)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                fit = fit_axis_dynamics(files[f"{kind}_{ax}"], ax, model_path=path,
                                        sample_time_s=SAMPLE_TIME_S if kind == "frf" else None)
            for w in caught:                  # named by the file they are about (the demo fits four)
                warnings.warn_explicit(f"{files[f'{kind}_{ax}'].name}: {w.message}", w.category, w.filename,
                                       w.lineno)
            update_model(path, ax, "dynamics", fit.section)
            res.dynamics_fits[(kind, ax)] = fit
            say(f"fit-dynamics   {ax} ({kind:9s}): {_mode_text(fit.estimate)}, orders "
                f"{fit.section['orders']['zeros']}/{fit.section['orders']['poles']}, fit {fit.fit_percent:.2f} %")
    res.seconds["dynamics"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for ax in AXES:
        fit = fit_axis_hysteresis(files[f"sine_{ax}_10V"], ax, model_path=res.model_paths["broadband"],
                                  validate_path=files[f"sine_{ax}_5V"])
        update_model(res.model_paths["broadband"], ax, "hysteresis", fit.section)
        res.hysteresis_fits[ax] = fit
        m, v = fit.fitter.metrics_, fit.section.get("validation", {})
        say(f"fit-hysteresis {ax}: {fit.fitter.model_.n_operators} operators, RMS {m.rms_error_um * 1e3:.1f} nm, "
            f"held-out 5 V RMS {v.get('rms_error_um', float('nan')) * 1e3:.1f} nm (the broadband fit's noise "
            f"estimate {_noise_um(res, ax) * 1e3:.1f} nm)")
    # the FRF model: the same file with the FRF's dynamics (the hysteresis as fitted with the broadband D)
    doc, frf = read_json(res.model_paths["broadband"]), read_json(res.model_paths["frf"])
    for ax in AXES:
        doc["axes"][ax]["dynamics"] = frf["axes"][ax]["dynamics"]
    write_json_atomic(res.model_paths["frf"], doc)
    res.seconds["hysteresis"] = time.perf_counter() - t0


def _control(res: StageResult, files: dict, seed: int, say) -> None:
    from piezo_ident.control.controller import save_controller
    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.export import export_controller
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.report.common import format_ms
    from piezo_ident.simulate.validate import validate_controller

    spec = res.settling_time_s
    truth = load_model(files["truth"])
    t0 = time.perf_counter()
    res.controller_paths = {"broadband": res.out_dir / "controller.json", "frf": res.out_dir / "controller_frf.json"}
    for kind in KINDS:
        syn = synthesize_controller(load_model(res.model_paths[kind]), spec)
        save_controller(syn.controller, res.controller_paths[kind])
        res.synthesis[kind] = syn
        say(f"synth-imc {kind:9s}: " + "; ".join(
            f"{ax} " + ", ".join(f"{d.mode.frequency_hz:.0f} Hz {d.treatment}" for d in des.resonance.modes)
            + f" (worst perturbed loop {format_ms(des.resonance.check.worst_settling_time_s)})"
            for ax, des in syn.designs.items() if des.resonance is not None)
            + ("" if syn.meets_spec else " -> not robust at the spec"))
    res.seconds["synthesis"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for kind in KINDS:
        val = validate_controller(res.synthesis[kind].controller, truth, rng=np.random.default_rng(seed),
                                  step_um=STEP_UM, segment_s=SEGMENT_SPECS * spec)
        res.validation[kind] = val
        say(f"validate {kind:9s} on the device: {'PASSED' if val.passed else 'MISSED'} (" + ", ".join(
            f"{ax} {format_ms(s.settling_time_s)}, overshoot {s.overshoot_pct:.1f} %, static error "
            f"{s.static_error_um * 1e3:+.1f} nm" for ax, s in val.axes.items()) + ")")
    res.seconds["validation"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ctrl = res.synthesis["broadband"].controller
    res.exported = list(export_controller(ctrl, "c", res.out_dir / "export").files)
    res.exported += export_controller(ctrl, "matlab", res.out_dir / "export" / "piezo_controller.m").files
    res.seconds["export"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res.survey = spec_survey(load_model(res.model_paths["broadband"]), SURVEY_SPECS_S)
    res.seconds["survey"] = time.perf_counter() - t0


def spec_survey(model: dict, specs_s) -> list[dict]:
    """The design at each spec of ``specs_s`` on ``model``: per axis the treatment of each mode, robust or not,
    the worst perturbed loop and the largest step within the voltage limits.

    Returns
    -------
    list of dict
        One row per spec and axis: ``spec_s``, ``axis``, ``treatments``, ``robust``, ``worst_settling_s``,
        ``worst_overshoot``, ``max_step_um``, ``full_range_um``, ``suggested_s``.
    """
    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.errors import PiezoIdentWarning

    rows = []
    for spec in specs_s:
        with warnings.catch_warnings():
            # a spec that is not met robustly or asks beyond the limits is what this survey reports
            warnings.simplefilter("ignore", PiezoIdentWarning)
            syn = synthesize_controller(model, spec)
        for ax, des in syn.designs.items():
            r = des.resonance
            rows.append({"spec_s": float(spec), "axis": ax, "meets_spec": bool(des.meets_spec),
                         "treatments": [d.treatment for d in r.modes] if r else [],
                         "robust": bool(r.robust) if r else True,
                         "worst_settling_s": float(r.check.worst_settling_time_s) if r else float("nan"),
                         "worst_overshoot": float(r.check.worst_overshoot) if r else float("nan"),
                         "max_step_um": float(des.voltage.max_step_um), "full_range_um": float(des.voltage.step_um),
                         "suggested_s": r.suggested_settling_time_s if r else None})
    return rows


def _mode_text(est) -> str:
    from piezo_ident.simulate.stage_dataset import main_mode

    m = main_mode(est)
    mode = "no mode" if m is None else f"mode {m['frequency_hz']:.2f} Hz, damping {m['damping']:.4f}"
    return f"{mode}, delay {est.delay_s / est.sample_time_s:.3f} samples" if est.sample_time_s else mode


def _noise_um(res: StageResult, axis: str) -> float:
    """The sensor noise the broadband fit of ``axis`` estimated (its residual RMS at the noise level), µm."""
    m = res.dynamics_fits[("broadband", axis)].estimate.metrics
    return float(m.get("noise_estimate_um") or m.get("residual_rms_um", float("nan")))
