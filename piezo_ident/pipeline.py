"""The whole chain in one short function: experiment plan -> recordings -> model -> controller -> verified loop.

:func:`run_pipeline` is exactly what a user does by hand with the commands (the README shows both);
``piezo-ident demo`` calls it with the embedded simulated device in place of the rig::

    excite         -o plan/                                   (the default experiment plan)
    simulate-plan  plan/ --device truth.json --seed 2012      (the rig: y and z written into each file)
    fit-all        plan/ -o model.json                        (every path, in order; the experiment's report page)
    synth-imc      model.json --settling-time 0.02                  (2x2 IMC: cross terms cancel the coupling)
    synth-imc      model.json --settling-time 0.02 --decouple off   (decentralised, for comparison)
    synth-imc      model.json --settling-time 0.02 --design static --decouple off   (the paper's C = F/K)
    validate       controller.json --model model.json
    export         controller.json --format c -o export/      (and --format matlab)

Given a recorded plan (``dataset_dir``: the embedded ``datasets/paper-cantilever`` or the user's own
recordings), the first two steps are skipped.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

AXES = ("y", "z")
CROSS = (("y", "z"), ("z", "y"))  # (input axis, output axis)


@dataclass
class PipelineResult:
    """What :func:`run_pipeline` produced: files, fits, designs and validations.

    ``plan_fit`` is the :class:`~piezo_ident.identify.fit_all.PlanFit`; ``dynamics_fits`` and
    ``hysteresis_fits`` are its fits by path; ``simulated`` the
    :class:`~piezo_ident.simulate.plan.SimulatedPlan` when the plan was played here (else None).
    """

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
    plan_dir: Path | None = None
    plan_fit: object = None
    simulated: object = None
    exported: list = field(default_factory=list)

    def rebase(self, out_dir: Path) -> None:
        """Point the paths at ``out_dir`` after the staged files were moved there."""
        old = self.out_dir
        self.out_dir = out_dir
        for name in ("model_path", "controller_path", "static_controller_path", "decentralised_controller_path"):
            setattr(self, name, out_dir / getattr(self, name).relative_to(old))
        if self.plan_dir is not None and self.plan_dir.is_relative_to(old):
            self.plan_dir = out_dir / self.plan_dir.relative_to(old)
        self.exported = [out_dir / Path(p).relative_to(old) for p in self.exported]
        if self.plan_fit is not None:
            self.plan_fit.plan_dir, self.plan_fit.model_path = self.plan_dir, self.model_path
        for key, value in list(self.report.items()):
            if isinstance(value, Path):
                self.report[key] = out_dir / value.relative_to(old)
            elif isinstance(value, list):
                self.report[key] = [out_dir / Path(v).relative_to(old) for v in value]

    @property
    def passed(self) -> bool:
        """True when the full design meets the spec on the identified model."""
        return bool(self.validation["full"].passed)


def run_pipeline(dataset_dir: str | Path | None, out_dir: str | Path, *, settling_time_s: float = 0.02,
                 settling_band: float = 0.05, seed: int = 0, device_model: str | Path | None = None,
                 play_seed: int | None = None, report: bool = True,
                 progress: Callable[[str], None] | None = None) -> PipelineResult:
    """Plan and play the experiment (or take a recorded one), fit every path, synthesise the IMC (2x2,
    decentralised, static), validate, export, report.

    Parameters
    ----------
    dataset_dir : path-like or None
        A recorded plan (``plan.json`` and its files with y and z, e.g. ``datasets/paper-cantilever``);
        None: the default plan is written into ``out_dir/plan`` (``excite``, in uncompressed ``.mat`` files:
        the fastest to write and read) and played on ``device_model`` (``simulate-plan``).
    out_dir : path-like
        Where ``model.json``, ``controller.json`` (the full design; with cross terms cancelling the coupling
        when the model has coupling paths), ``controller_decentralised.json`` (the same without cross terms),
        ``controller_static.json`` (the paper's static design, decentralised), ``export/`` (the C and MATLAB
        files of ``controller.json``), the played plan and the report go.
    settling_time_s, settling_band : float
        The closed-loop spec (paper: 20 ms, 5 % band).
    seed : int
        Seed of the sensor noise in the closed-loop simulations.
    device_model : path-like, optional
        The true plant (``truth.json`` of a simulated dataset): the plan is played on it when
        ``dataset_dir`` is None, and the controller is also validated on it, as it would be on the real device.
    play_seed : int, optional
        Seed of the sensor noise of the played plan (default
        :data:`piezo_ident.simulate.dataset.PLAN_SEED`: the embedded dataset's recordings).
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
    from piezo_ident.io.plan import read_plan

    say = progress or (lambda line: None)
    out_dir = Path(out_dir)
    if dataset_dir is None:
        if device_model is None:
            raise InputError("give a recorded plan or a device model to play the plan on")
        from piezo_ident.identify.plan import design_plan

        sample_time_s = design_plan().sample_time_s
    else:
        sample_time_s = read_plan(dataset_dir).sample_time_s
    check_spec(settling_time_s, sample_time_s, settling_band)  # before minutes of fitting, not after
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"cannot write into {out_dir}: it is a file, not a directory")
    # Everything is made in a staging folder and moved into place at the end: a run that fails
    # leaves the previous model, controllers and report as they were (and no new folder).
    with staged_directory(out_dir) as staging:
        plan_dir, simulated = _recorded_plan(staging, dataset_dir, device_model, play_seed, say)
        res = _run(staging, plan_dir, settling_time_s, settling_band, seed, device_model, report, say, simulated)
    res.rebase(out_dir)
    if res.report:
        say(f"report: {res.report['html']}")
    return res


def _recorded_plan(out_dir: Path, dataset_dir, device_model, play_seed, say):
    """The recorded plan to fit: ``dataset_dir``, or the default plan written and played in ``out_dir/plan``."""
    if dataset_dir is not None:
        say(f"recorded plan {dataset_dir}")
        return Path(dataset_dir), None
    from piezo_ident.simulate.dataset import PLAN_SEED, record_default_plan

    seed = PLAN_SEED if play_seed is None else play_seed
    # uncompressed .mat: 26 MB instead of 7 MB, but no zlib (0.7 s of CPU to write, 0.1 s per reading)
    plan, simulated = record_default_plan(out_dir / "plan", device_model, seed, fmt="mat", compress=False)
    say(f"excite: the default plan, {len(plan.experiments)} files, {plan.total_duration_s:.0f} s of rig time; "
        f"simulate-plan: played on {device_model} (seed {seed})")
    return out_dir / "plan", simulated


def _run(out_dir: Path, plan_dir: Path, settling_time_s: float, settling_band: float, seed: int,
         device_model, report: bool, say, simulated=None) -> PipelineResult:
    from piezo_ident.control.controller import save_controller
    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.errors import PiezoIdentWarning
    from piezo_ident.identify.fit_all import fit_plan
    from piezo_ident.io.modelfile import load_model
    from piezo_ident.report.common import format_ms
    from piezo_ident.simulate.validate import validate_controller

    model_path = out_dir / "model.json"
    res = PipelineResult(out_dir, model_path, out_dir / "controller.json", out_dir / "controller_static.json",
                         out_dir / "controller_decentralised.json", {})

    res.plan_dir, res.simulated = plan_dir, simulated
    res.plan_fit = fit_plan(plan_dir, model_path, progress=lambda line: say("fit-all " + line))
    if not res.plan_fit.complete:
        from piezo_ident.errors import FitError

        raise FitError("fit-all could not fit both axes: " + "; ".join(res.plan_fit.notes))
    res.dynamics_fits, res.hysteresis_fits = res.plan_fit.dynamics, res.plan_fit.hysteresis
    res.model = res.plan_fit.model

    # the main controller cancels the coupling (2x2 IMC) when the model has coupling paths; the decentralised
    # one is the same design without cross terms, the static one the paper's C = F/K (decentralised, as the paper)
    runs = (("full", "full", "auto", res.controller_path),
            ("decentralised", "full", "off", res.decentralised_controller_path),
            ("static", "static", "off", res.static_controller_path))
    said: set = set()
    for name, design, decouple, path in runs:
        # the comparison designs' warnings once, and named: the same sentence twice reads as two problems
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", PiezoIdentWarning)
            syn = synthesize_controller(res.model, settling_time_s, design=design, settling_band=settling_band,
                                        decouple=decouple)
        for w in caught:
            text = str(w.message)
            if not issubclass(w.category, PiezoIdentWarning):
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
            elif text not in said:
                said.add(text)
                named = text if name == "full" or f"{name} design" in text else f"the {name} design: {text}"
                warnings.warn(named, PiezoIdentWarning, stacklevel=2)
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

    res.exported = _export(res.synthesis["full"].controller, out_dir / "export")
    say(f"export: {', '.join(p.name for p in res.exported)} (C99 and MATLAB) in export/")

    if report:
        from piezo_ident.report.demo import write_demo_report

        res.report = write_demo_report(res, device_model=device_model)
    return res


def _export(controller, out_dir: Path) -> list:
    """The controller as C99 (``piezo_controller.h/.c``) and a MATLAB script, as ``export`` writes them."""
    from piezo_ident.export import export_controller

    files = list(export_controller(controller, "c", out_dir).files)
    files += export_controller(controller, "matlab", out_dir / "piezo_controller.m").files
    return files


def run_demo(dataset_dir: str | Path | None, out_dir: str | Path, *, workers: int | None = None,
             progress: Callable[[str], None] | None = None, **pipeline) -> tuple:
    """The demo's two chains: :func:`run_pipeline` (the cantilever) and
    :func:`~piezo_ident.pipeline_stage.run_demo_stage` (the resonant stage, into ``out_dir/resonant-stage``).

    Parameters
    ----------
    dataset_dir, out_dir, progress, **pipeline
        As :func:`run_pipeline` (``pipeline``: ``settling_time_s``, ``seed``, ``device_model``, ``report`` ...;
        ``seed`` and ``report`` are the resonant stage's too).
    workers : int, optional
        2 (the default on a machine with two cores or more): the resonant stage runs in another interpreter
        (:class:`~piezo_ident.io.worker.Elsewhere`) from the start, beside the cantilever's chain (its lines are
        said once it is done), and that interpreter then takes the calls the cantilever's chain makes
        elsewhere (:func:`~piezo_ident.io.worker.interpreters`); 1: one after the other.  The outputs are the
        same.

    Returns
    -------
    (PipelineResult, StageResult)

    Notes
    -----
    The two chains share no file: each makes its outputs in its own staging folder inside ``out_dir`` (made
    first for that) and moves them into place when done.  When the cantilever's chain fails, the other
    interpreter is stopped and a folder this call made is removed again; outputs already there stay as they
    were.
    """
    import shutil

    from piezo_ident.errors import InputError
    from piezo_ident.io.worker import Elsewhere, interpreters, second_core, sharing_cores, warm
    from piezo_ident.pipeline_stage import STAGE_DIR, run_demo_stage

    out = Path(out_dir)
    stage_kw = {k: pipeline[k] for k in ("seed", "report") if k in pipeline}
    if workers is None:
        workers = 2 if second_core() else 1
    if workers < 2:
        res = run_pipeline(dataset_dir, out, progress=progress, **pipeline)
        return res, run_demo_stage(out, progress=progress, **stage_kw)
    if out.exists() and not out.is_dir():
        raise InputError(f"cannot write into {out}: it is a file, not a directory")
    made = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot write into {out}: {exc.strerror or exc}") from None
    with interpreters():         # the one the resonant stage ran in then draws report figures, fit-all's ...
        stage = Elsewhere.start(run_demo_stage, out, progress=progress, **stage_kw)
        # an interpreter for fit-all's second input, its imports done while this one plays the plan
        Elsewhere.start(warm, "piezo_ident.identify.fit_all", "piezo_ident.identify.dynamics",
                        "piezo_ident.identify.broadband_check", "piezo_ident.identify.hysteresis.from_files",
                        "scipy.optimize", "scipy.signal", "scipy.io")
        try:
            with sharing_cores():
                res = run_pipeline(dataset_dir, out, progress=progress, **pipeline)
        except BaseException:
            stage.cancel()
            for left in out.glob(f".{STAGE_DIR}.*.tmp"):     # its staging folder, when it was stopped in its work
                shutil.rmtree(left, ignore_errors=True)
            for p in made:                                   # out_dir first, then the parents made for it
                shutil.rmtree(p, ignore_errors=True)
            raise
        return res, stage.result()
