"""Fit everything a recorded experiment plan supports, in the right order (``piezo-ident fit-all``; docs/file-formats.md).

:func:`fit_plan` reads ``PLAN_DIR/plan.json`` and every recorded file, checks each against the plan
(:func:`piezo_ident.io.plan.load_experiment`: the planned inputs, the planned length, the plan's sample time,
the output column of every axis, ``y`` and ``z`` for the paper's device), then per input ``a`` the plan drives
(``o`` each other axis of the plan: any number of them, N×(N−1) cross paths for N axes):

1. **dynamics** from ``steps_<a>`` with :func:`~piezo_ident.identify.dynamics.fit_axis_dynamics` (a step
   fit, as the plan says): the direct path ``a -> a`` and every cross path ``a -> o``, each with its orders
   chosen from the data (BIC against the noise level) and an input delay when the data show one.  A cross
   path the step fit cannot see above the sensor noise is recorded as negligible
   (``axes.<o>.coupling.<a>.negligible``: no hysteresis, no dynamics, so every reader leaves it out);
2. **hysteresis** of these paths from ``hysteresis_<a>`` with
   :func:`~piezo_ident.identify.hysteresis.fit_axis_hysteresis`, each path's dynamics accounted for, from
   the sample where the sweep has wiped the operators' memory (the plan's ``memory_wiped_s``: the state before
   it is not identifiable), validated on the held-out ``hysteresis_<a>_check``; the initial state is then
   rested at the operating voltage (every operator at it: the state at the start of a file is not identifiable
   once the memory is wiped, and at rest at the operating voltage, whatever its history, each operator is
   within its radius of it) and the inverse recomputed from it;
3. **broadband check** of the direct path's D(s) on ``broadband_<a>``
   (:mod:`piezo_ident.identify.broadband_check`: through the fitted hysteresis, hence after it), its agreement
   stored beside the dynamics (``axes.<a>.dynamics.broadband_check``) and reported; D stays the step fit's.

The plan's voltage limits become each axis's ``voltage_limits`` (what synth-imc and validate clip to), and a
``plan_fit`` section records what was fitted from which file.  MODEL.json is written once, atomically, at the
end (the fits work on a temporary copy; an existing MODEL.json is merged: the sections fitted replace theirs,
everything else is kept).

A missing recording skips the fits that need it, with a sentence, and the rest go on; a file without its
output columns, or one that is not the file the plan wrote, is bad input (nothing is written).  The model is
*complete* when every input the plan drives has the hysteresis and dynamics of its direct path.
"""

from __future__ import annotations

import os
import re
import tempfile
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from piezo_ident.errors import FitError, InputError, ModelError, PiezoIdentWarning
from piezo_ident.io.plan import Plan
from piezo_ident.threads import one_blas_thread

DIRECT_OPERATORS = 15
CROSS_OPERATORS = 7
#: the plan's experiment kinds fit-all uses
KINDS = ("steps", "broadband", "hysteresis", "hysteresis_check")


def branch_paths(plan: Plan, axis: str) -> tuple:
    """The paths of one driven input: ``(axis, axis)``, then ``(axis, o)`` for every other axis of the plan."""
    return ((axis, axis),) + tuple((axis, o) for o in plan.inputs if o != axis)


def path_label(path: tuple) -> str:
    """``'y'`` for the direct path of y, ``'U_y -> z'`` for a cross path."""
    i, o = path
    return o if i == o else f"U_{i} -> {o}"


@dataclass
class PathFit:
    """What fit-all did for one path ``(input axis, output axis)``.

    Attributes
    ----------
    path : (str, str)
    dynamics : AxisDynamicsFit or None
    hysteresis : AxisHysteresisFit or None
        Its ``section`` is the one written (initial state rested at the operating voltage).
    broadband : BroadbandCheck or None
    negligible : dict or None
        For a cross path too weak to fit: ``{"reason": ..., "source": file}``.
    notes : list of str
        Sentences: what was skipped or changed, and why.
    warnings : list of str
        The fits' own warnings (similar ones grouped).
    """

    path: tuple
    dynamics: object = None
    hysteresis: object = None
    broadband: object = None
    negligible: dict | None = None
    notes: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    @property
    def label(self) -> str:
        return path_label(self.path)

    @property
    def is_direct(self) -> bool:
        return self.path[0] == self.path[1]

    @property
    def complete(self) -> bool:
        return self.dynamics is not None and self.hysteresis is not None


@dataclass
class PlanFit:
    """The result of :func:`fit_plan`.

    Attributes
    ----------
    plan_dir, model_path : Path
    plan : Plan
        As read from ``plan.json`` (no signals).
    model : dict
        The MODEL.json document written.
    paths : dict
        ``{(in, out): PathFit}`` for every path of the inputs the plan drives.
    recordings : dict
        ``{file: Recording}`` of the files found (checked against the plan).
    missing : list of str
        The plan's files that were not there.
    """

    plan_dir: Path
    model_path: Path
    plan: Plan
    model: dict
    paths: dict
    recordings: dict
    missing: list

    @property
    def dynamics(self) -> dict:
        """``{(in, out): AxisDynamicsFit}`` of the paths whose dynamics were fitted."""
        return {k: p.dynamics for k, p in self.paths.items() if p.dynamics is not None}

    @property
    def hysteresis(self) -> dict:
        """``{(in, out): AxisHysteresisFit}`` of the paths whose hysteresis was fitted."""
        return {k: p.hysteresis for k, p in self.paths.items() if p.hysteresis is not None}

    @property
    def complete(self) -> bool:
        """Every input the plan drives has the hysteresis and dynamics of its direct path (synth-imc can use it)."""
        return all(self.paths[(a, a)].complete for a in self.plan.axes)

    @property
    def notes(self) -> list:
        return [f"{p.label}: {n}" for p in self.paths.values() for n in p.notes]

    @property
    def warnings(self) -> list:
        return [w for p in self.paths.values() for w in p.warnings]

    def summary(self) -> dict:
        """The result summary (``--json``)."""
        from piezo_ident.identify.fit_all_text import plan_fit_summary

        return plan_fit_summary(self)

    def text(self) -> str:
        """The table fit-all prints."""
        from piezo_ident.identify.fit_all_text import plan_fit_table

        return plan_fit_table(self)


def fit_plan(plan_dir: str | os.PathLike, model_path: str | os.PathLike, *,
             progress: Callable[[str], None] | None = None, workers: int | None = None,
             trust_units: bool = False) -> PlanFit:
    """Fit every path a recorded plan supports and write MODEL.json once (the ``fit-all`` command).

    Parameters
    ----------
    plan_dir : path-like
        A directory written by ``piezo-ident excite`` whose files hold the measured output of every axis (µm).
    model_path : path-like
        MODEL.json to write (an existing one is merged: the fitted sections replace theirs).
    progress : callable, optional
        Called with one line per fit (with two workers, each input's lines once its fits are done).
    workers : int, optional
        Processes to fit the inputs' paths in (each input's files and paths are independent of the others'):
        default 2 on a machine with two cores or more (the second in another interpreter:
        :class:`piezo_ident.io.worker.Elsewhere`), else 1.  The result is
        the same either way.
    trust_units : bool
        Fit recordings whose scale no piezo actuator has (each such fit is refused otherwise, with a note naming
        the likely unit mistake: :func:`piezo_ident.io.units.check_plausible_scale`).

    Returns
    -------
    PlanFit
        ``complete`` says whether every driven input has its direct path's hysteresis and dynamics.

    Raises
    ------
    InputError
        No ``plan.json``; a recording whose inputs, length or sample time are not the plan's, or without the
        output columns; none of the plan's files there; a MODEL.json that cannot be written.  Nothing is
        written then.
    ModelError
        ``model_path`` exists but is not a piezo-ident model.

    References
    ----------
    Paper section II-B (the characterisation), IV-B (dynamics, eq. 7-8), III (hysteresis, eq. 2), eq. 6
    (coupling); docs/file-formats.md, the experiment plan.
    """
    with one_blas_thread():
        from piezo_ident.io.files import write_json_atomic
        from piezo_ident.io.modelfile import check_model, load_model, new_model
        from piezo_ident.io.plan import load_experiment, read_plan

        say = progress or (lambda line: None)
        plan_dir, model_path = Path(plan_dir), Path(model_path)
        plan = read_plan(plan_dir)
        if model_path.is_dir():
            raise InputError(f"cannot write the model to {model_path}: it is a directory")
        base = load_model(model_path) if model_path.exists() else new_model()     # a foreign file: before fitting
        recordings, missing = {}, []
        for exp in plan.experiments:
            if (plan_dir / exp.file).exists():
                recordings[exp.file] = load_experiment(plan_dir, plan, exp)
            else:
                missing.append(exp.file)
        if not recordings:
            raise InputError(f"{plan_dir} holds none of the plan's recordings ({', '.join(missing)}): play each file on "
                             f"the rig and write the measured {', '.join(plan.inputs)} into it")
        for name in missing:
            say(f"missing {name}: the fits that need it are skipped")
        files = _files(plan)
        doc = _start(base, plan, [k for a in plan.axes for k in branch_paths(plan, a)])
        paths = {}
        with tempfile.TemporaryDirectory(prefix="piezo-ident-fit-all-") as tmp:
            jobs = [_Branch(a, plan, plan_dir, Path(tmp) / f"model_{a}.json", doc, set(recordings), files,
                            {e.file: recordings[e.file] for e in plan.experiments
                             if e.axis == a and e.kind == "broadband" and e.file in recordings}, trust_units)
                    for a in plan.axes]
            for fits, lines, sections in _run_branches(jobs, workers, say):
                for line in lines:
                    say(line)
                for pf in fits.values():
                    for w in pf.warnings:
                        warnings.warn(w, PiezoIdentWarning, stacklevel=2)
                paths.update(fits)
                for (i, o), sec in sections.items():
                    if i == o:
                        doc["axes"][o].update(sec)
                    else:
                        doc["axes"][o].setdefault("coupling", {})[i] = sec
        paths = {k: paths[k] for a in plan.axes for k in branch_paths(plan, a)}
        from piezo_ident.identify.creep import fit_plan_creep

        for line in fit_plan_creep(doc, plan, recordings):     # after every path's fast model
            say(line)
        doc["plan_fit"] = _record(plan, plan_dir, paths, missing)
        for a in plan.axes:
            if not paths[(a, a)].complete:
                lacks = " and ".join(p for p, f in (("dynamics", paths[(a, a)].dynamics),
                                                    ("hysteresis", paths[(a, a)].hysteresis)) if f is None)
                warnings.warn(f"the model has no {lacks} for axis {a} (see the notes above): synth-imc needs both",
                              PiezoIdentWarning, stacklevel=2)
        check_model(doc, str(model_path))
        write_json_atomic(model_path, doc)
        return PlanFit(plan_dir=plan_dir, model_path=model_path, plan=plan, model=doc, paths=paths,
                       recordings=recordings, missing=missing)


def _files(plan: Plan) -> dict:
    """``{(kind, axis): PlanExperiment}`` of the plan."""
    out = {}
    for exp in plan.experiments:
        if exp.kind in KINDS:
            out.setdefault((exp.kind, exp.axis), exp)
    return out


def _start(base: dict, plan: Plan, paths: list) -> dict:
    """The working document: the existing model, the plan's voltage limits, the paths to fit cleared."""
    import copy

    doc = copy.deepcopy(base)
    for ax in plan.inputs:
        sec = doc["axes"].setdefault(ax, {})
        sec["voltage_limits"] = [float(v) for v in plan.voltage_limits_v[ax]]
    for (i, o) in paths:
        sec = doc["axes"][o]
        if i == o:
            for part in ("dynamics", "hysteresis"):
                sec.pop(part, None)
        else:
            sec.setdefault("coupling", {}).pop(i, None)
    return doc


@dataclass
class _Branch:
    """The fits of one input's paths: its files only, its own working model file."""

    axis: str
    plan: Plan
    plan_dir: Path
    work: Path
    doc: dict
    recorded: set
    files: dict
    broadband: dict
    trust_units: bool = False


def _run_branches(jobs: list, workers: int | None, say) -> list:
    """``[(PathFits, progress lines, sections)]`` per branch, in order.

    With ``w`` workers the inputs are dealt out in turn: this process fits inputs 1, w + 1, ..., each other
    Python process (:class:`piezo_ident.io.worker.Elsewhere`) inputs k, w + k, ... (the inputs share nothing
    but the plan).  Their start-up (the imports) overlaps this one's fits; when one fails for any reason its
    inputs are fitted here instead: the same fits, the same result.
    """
    from piezo_ident.io.worker import Elsewhere, second_core, sharing_cores

    if workers is None:
        workers = 2 if second_core() else 1
    if workers < 2 or len(jobs) < 2:
        return [_fit_branch(job, say) for job in jobs]
    workers = min(workers, len(jobs))
    children = [Elsewhere.start(_fit_branches, jobs[k::workers]) for k in range(1, workers)]
    try:
        with sharing_cores():
            here = [_fit_branch(job, say) for job in jobs[::workers]]
    except BaseException:
        for child in children:              # nothing waits for them any more
            child.cancel()
        raise
    dealt = [here] + [child.result() for child in children]
    return [dealt[n % workers][n // workers] for n in range(len(jobs))]


def _fit_branches(jobs: list) -> list:
    """:func:`_fit_branch` of each job, in order (one other process's share)."""
    return [_fit_branch(job) for job in jobs]


def _fit_branch(job: _Branch, say=None):
    """Every fit of one input's paths (:func:`fit_plan`): ``(PathFits, progress lines, sections)``."""
    from piezo_ident.io.files import write_json_atomic
    from piezo_ident.io.modelfile import load_model, path_section

    lines = []
    fitter = _Fitter(job, say or lines.append)
    fits = {k: PathFit(k) for k in branch_paths(job.plan, job.axis)}
    write_json_atomic(job.work, job.doc)
    for pf in fits.values():
        fitter.dynamics(pf)
    for pf in fits.values():
        fitter.hysteresis(pf)
    fitter.broadband(fits[(job.axis, job.axis)])
    doc = load_model(job.work)
    sections = {}
    for (i, out) in fits:
        sec = path_section(doc, out, None if i == out else i)
        if i == out:
            sections[(i, out)] = {k: sec[k] for k in ("dynamics", "hysteresis") if k in sec}
        elif sec:
            sections[(i, out)] = sec
    return fits, lines, sections


class _Fitter:
    """The fits of one input's paths, each on the branch's working model file (:func:`fit_plan`)."""

    def __init__(self, job: _Branch, say):
        self.plan, self.plan_dir, self.work, self.files = job.plan, job.plan_dir, job.work, job.files
        self.recorded, self.broadband_recordings, self.say = job.recorded, job.broadband, say
        self.trust_units = job.trust_units

    def _file(self, kind: str, axis: str):
        """The plan's experiment of this kind on this input, when it was recorded (else None)."""
        exp = self.files.get((kind, axis))
        return exp if exp is not None and exp.file in self.recorded else None

    def _absent(self, kind: str, axis: str) -> str:
        exp = self.files.get((kind, axis))
        return f"{exp.file} is missing" if exp is not None else f"the plan has no {kind.replace('_', ' ')} file for U_{axis}"

    # ------------------------------------------------------------------------------------------- dynamics
    def dynamics(self, pf: PathFit) -> None:
        from piezo_ident.identify.dynamics import fit_axis_dynamics
        from piezo_ident.io.modelfile import update_model

        i, o = pf.path
        exp = self._file("steps", i)
        if exp is None:
            pf.notes.append(f"no dynamics: {self._absent('steps', i)}")
            return
        data = self.plan_dir / exp.file
        cross = None if pf.is_direct else i
        try:
            # the plan says what the file is (a step train): no guessing from the data; the orders and the
            # delay are chosen from the data (BIC against the noise level, a dead time when it pays)
            fit, caught = _caught(lambda: fit_axis_dynamics(data, o, from_axis=cross, kind="step",
                                                            trust_units=self.trust_units), self.plan_dir)
        except (InputError, FitError) as exc:
            if pf.is_direct:
                pf.notes.append(f"no dynamics: the step fit of {exp.file} failed ({_sentence(exc, self.plan_dir)})")
                return
            reason = _sentence(exc, self.plan_dir)
            pf.negligible = {"reason": reason, "source": exp.file,
                             "meaning": "the step fit cannot see this cross path above the sensor noise: left out "
                                        "of the model (no hysteresis, no dynamics)"}
            pf.notes.append(f"negligible: {reason}")
            holder = {"negligible": pf.negligible}
            self._set_path(o, i, holder)
            self.say(f"dynamics   {pf.label}: negligible ({reason})")
            return
        pf.dynamics = fit
        pf.warnings += _grouped(pf.label + " dynamics", caught)
        update_model(self.work, o, "dynamics", fit.section, coupling_from=cross)
        m = fit.fitter.metrics_
        self.say(f"dynamics   {pf.label}: {exp.file}, orders {fit.section['orders']['zeros']}/"
                 f"{fit.section['orders']['poles']}, fit {m.fit_percent:.2f} %, residual {1e3 * m.residual_rms_um:.3g} nm")

    def _set_path(self, o: str, i: str, holder: dict) -> None:
        from piezo_ident.io.files import write_json_atomic
        from piezo_ident.io.modelfile import load_model

        doc = load_model(self.work)
        doc["axes"].setdefault(o, {}).setdefault("coupling", {})[i] = holder
        write_json_atomic(self.work, doc)

    # ------------------------------------------------------------------------------------------ hysteresis
    def hysteresis(self, pf: PathFit) -> None:
        from piezo_ident.identify.hysteresis import fit_axis_hysteresis
        from piezo_ident.io.modelfile import update_model

        i, o = pf.path
        if pf.negligible is not None:
            return
        sweep = self._file("hysteresis", i)
        if sweep is None:
            pf.notes.append(f"no hysteresis: {self._absent('hysteresis', i)}")
            return
        check = self._file("hysteresis_check", i)
        if check is None:
            pf.notes.append(f"no held-out validation of the hysteresis: {self._absent('hysteresis_check', i)}")
        if pf.dynamics is None:
            pf.notes.append("hysteresis fitted without dynamics (none for this path): expect a larger error")
        # the fit and its validation both start where their sweep has wiped the operators' memory
        starts = [e.details.get("memory_wiped_s") for e in (sweep, check) if e is not None]
        start_s = max((float(s) for s in starts if s is not None), default=None)
        cross = None if pf.is_direct else i
        # with the path's dynamics accounted for, the steps carry its timing (their one-sample transitions);
        # a sweep of the range in seconds hardly does (a sample of delay moves its output by a few nm), and a
        # delay fitted to it would count twice
        delay = "0" if pf.dynamics is not None else "auto"
        try:
            fit, caught = _caught(lambda: fit_axis_hysteresis(
                self.plan_dir / sweep.file, o, model_path=self.work, from_axis=cross,
                validate_path=None if check is None else self.plan_dir / check.file, start_s=start_s,
                delay=delay, operators=DIRECT_OPERATORS if pf.is_direct else CROSS_OPERATORS,
                voltage_limits_v=tuple(self.plan.voltage_limits_v[i]), trust_units=self.trust_units), self.plan_dir)
        except (InputError, FitError, ModelError) as exc:
            pf.notes.append(f"no hysteresis: the fit of {sweep.file} failed ({_sentence(exc, self.plan_dir)})")
            return
        fit = _rested(fit, self.plan.operating_voltage_v[i])
        if pf.dynamics is not None:
            # the working copy the fit read D(s) from is gone: name where D(s) came from instead
            source = f"{Path(pf.dynamics.data[0].source).name} (the step fit of fit-all)"
            fit.section["fit"] = dict(fit.section["fit"], dynamics_source=source)
            fit = replace(fit, dynamics_source=source)
        pf.hysteresis = fit
        pf.warnings += _grouped(pf.label + " hysteresis", caught)
        update_model(self.work, o, "hysteresis", fit.section, coupling_from=cross)
        m, v = fit.fitter.metrics_, fit.section.get("validation")
        held = "" if v is None else f", held out {1e3 * v['rms_error_um']:.3g} nm ({v['rms_error_pct']:.3f} %)"
        self.say(f"hysteresis {pf.label}: {sweep.file}, {fit.fitter.model_.n_operators} operators, RMS "
                 f"{1e3 * m.rms_error_um:.3g} nm ({m.rms_error_pct:.3f} % of range){held}")

    # ------------------------------------------------------------------------------------------- broadband
    def broadband(self, pf: PathFit) -> None:
        from piezo_ident.identify.broadband_check import check_broadband
        from piezo_ident.io.modelfile import update_model
        from piezo_ident.models.hysteresis import PIModel

        i, o = pf.path
        exp = self._file("broadband", i)
        if exp is None:
            if (("broadband", i)) in self.files:
                pf.notes.append(f"no broadband check of D(s): {self._absent('broadband', i)}")
            return
        if not pf.complete:
            pf.notes.append("no broadband check of D(s): it needs the path's dynamics and hysteresis")
            return
        rec = self.broadband_recordings[exp.file]
        try:
            bb, caught = _caught(lambda: check_broadband(
                exp.file, rec[f"u_{i}"], rec[o], rec.sample_time_s, PIModel.from_dict(pf.hysteresis.section),
                pf.dynamics.section, exp.details), self.plan_dir)
        except (InputError, FitError) as exc:
            pf.notes.append(f"no broadband check of D(s): the fit of {exp.file} failed "
                            f"({_sentence(exc, self.plan_dir)})")
            return
        pf.broadband = bb
        pf.warnings += _grouped(pf.label + " broadband check", caught)
        pf.dynamics.section["broadband_check"] = bb.to_dict()
        update_model(self.work, o, "dynamics", pf.dynamics.section)
        if not bb.agrees:
            pf.warnings.append(f"{pf.label}: the broadband record {exp.file} disagrees with the step fit's D(s) by "
                               f"{bb.max_sigma:.1f} standard deviations ({bb.sentence()}); look at both fits' figures")
        self.say(f"broadband  {pf.label}: {exp.file}, {bb.sentence()}")


def _rested(fit, operating_voltage_v: float):
    """The hysteresis fit with its initial state at rest at the operating voltage (every operator there)."""
    from piezo_ident.models.hysteresis import PIModel

    section = dict(fit.section)
    model = PIModel.from_dict(section)
    rested = replace(model, initial_state=np.full(model.n_operators, float(operating_voltage_v)))
    section["initial_state"] = [float(x) for x in rested.initial_state]
    if "inverse" in section:
        section["inverse"] = rested.inverse().to_dict()
    section["fit"] = dict(section.get("fit", {}), initial_state=(
        f"at rest at the operating voltage {operating_voltage_v:g} V (every operator there); the state at the "
        f"file's start is not identifiable once the sweep has wiped the operators' memory"))
    return replace(fit, section=section)


def _caught(fn, plan_dir: Path | None = None):
    """``fn()`` and the texts of the PiezoIdentWarnings it issued (kept back: fit-all re-issues them grouped,
    naming the plan's files by their names in the plan folder, :func:`_in_plan`)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fn()
    return result, [_in_plan(str(w.message), plan_dir) for w in caught if issubclass(w.category, PiezoIdentWarning)]


def _in_plan(text: str, plan_dir: Path | None) -> str:
    """``text`` with the plan folder's path taken off the files it names: the fits are given the files' paths,
    fit-all's messages name them as the plan does (the demo's plan is in a staging folder nobody has seen)."""
    if plan_dir is None:
        return text
    for prefix in {str(plan_dir), str(Path(plan_dir).resolve())}:
        text = text.replace(prefix + os.sep, "")
    return text


def _grouped(where: str, messages: list) -> list:
    """One line per kind of message (``(and N more like it)``): :func:`fit_plan` re-issues them."""
    kinds: dict = {}
    for m in messages:
        kinds.setdefault(re.sub(r"[-+]?\d[\d.]*(e[-+]?\d+)?", "#", m), []).append(m)
    out = []
    for same in kinds.values():
        more = f" (and {len(same) - 1} more like it)" if len(same) > 1 else ""
        out.append(f"{where}: {same[0]}{more}")
    return out


def _sentence(exc: Exception, plan_dir: Path | None = None) -> str:
    return " ".join(_in_plan(str(exc), plan_dir).split()).rstrip(".")


def _record(plan: Plan, plan_dir: Path, paths: dict, missing: list) -> dict:
    """The ``plan_fit`` section of MODEL.json: what was fitted from which file."""
    out = {}
    for pf in paths.values():
        entry = {"notes": list(pf.notes)}
        if pf.dynamics is not None:
            entry["dynamics"] = Path(pf.dynamics.data[0].source).name
        if pf.hysteresis is not None:
            entry["hysteresis"] = pf.hysteresis.section.get("source")
            v = pf.hysteresis.section.get("validation")
            entry["validation"] = None if v is None else v.get("source")
        if pf.broadband is not None:
            entry["broadband_check"] = pf.broadband.file
        if pf.negligible is not None:
            entry["negligible"] = True
        out[pf.label] = entry
    # provenance by name: the plan folder's own name, never a machine's path (nor the demo's staging folder)
    return {"plan_dir": Path(plan_dir).resolve().name, "sample_time": plan.sample_time_s,
            "rig_time_s": plan.total_duration_s, "duration": plan.duration, "missing": list(missing), "paths": out,
            "method": "piezo_ident.identify.fit_all.fit_plan"}
