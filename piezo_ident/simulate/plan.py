"""Play an experiment plan on a simulated device: what the user does on the rig, for the demo and the tests.

:func:`simulate_plan` reads every file of PLAN_DIR (checked against ``plan.json``: the planned inputs, the
planned length), runs the device's open-loop response (:meth:`piezo_ident.simulate.plant.Cantilever.simulate`, a
device of any number of axes, sensor noise and quantisation included) and writes the measured output of every
axis (µm; ``y`` and ``z`` for the paper's device) into the same file
(same rows, other columns kept), each file atomically.  The device rests at the plan's operating voltages
before every file, as the plan asks of the user.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from piezo_ident.errors import InputError, ModelError
from piezo_ident.io.plan import load_experiment, read_plan, write_outputs
from piezo_ident.simulate.plant import Cantilever


@dataclass(frozen=True)
class SimulatedPlan:
    """What :func:`simulate_plan` did: the files it wrote and the device it played them on.

    ``static_um[file][(in, out)]`` is the true hysteresis output of each path over each file (µm, noiseless,
    before its D(s)), in the operator states the files left each other: the static map a fit should recover.
    """

    plan_dir: Path
    files: tuple
    device: Cantilever
    total_duration_s: float
    static_um: dict = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict:
        return {"plan_dir": str(self.plan_dir), "files": [str(f) for f in self.files],
                "sample_time": float(self.device.sample_time_s), "total_duration_s": self.total_duration_s,
                "noise_std_um": {ax: float(self.device.noise_std_um.get(ax, 0.0)) for ax in self.device.axes},
                "coupling_paths": sorted(f"{i}->{o}" for (i, o) in self.device.paths if i != o)}


def device_from(device, sample_time_s: float) -> Cantilever:
    """The simulated device (a :class:`~piezo_ident.simulate.plant.Cantilever`, any number of axes) at
    ``sample_time_s`` from a device, a MODEL.json document or its path (every axis of it).

    Raises
    ------
    InputError
        A file that is missing or not JSON.
    ModelError
        A document that is not a piezo-ident model, or lacks a complete hysteresis and dynamics on an axis.
    """
    if isinstance(device, Cantilever):
        return device if device.sample_time_s == sample_time_s else replace(device, sample_time_s=sample_time_s)
    from piezo_ident.io.modelfile import check_model, load_model

    if isinstance(device, (str, os.PathLike)):
        where = str(device)
        model = load_model(device)
    else:
        where = "the device model"
        model = check_model(device, where)
    try:
        return Cantilever.from_model(model, sample_time_s=sample_time_s)
    except ModelError as exc:
        raise ModelError(f"{where} cannot serve as the simulated device: {exc}") from None


def simulate_plan(plan_dir: str | os.PathLike, device, rng: np.random.Generator | None = None, *,
                  compress: bool = True) -> SimulatedPlan:
    """Play every file of a plan on a simulated device and write the measured outputs into the files.

    Parameters
    ----------
    plan_dir : path-like
        A directory written by ``piezo-ident excite`` (:func:`piezo_ident.io.plan.write_plan`).
    device : Cantilever, dict or path-like
        The device: a plant, or a MODEL.json document or file (a dataset's ``truth.json``) with the
        hysteresis and dynamics of every axis (coupling paths where present, sensor noise and quantisation
        from its sensor section); its axes must be the plan's.
    rng : numpy.random.Generator, optional
        Sensor noise; ``numpy.random.default_rng(0)`` when omitted.
    compress : bool
        ``.mat`` files written back compressed (:func:`~piezo_ident.io.plan.write_outputs`).

    Returns
    -------
    SimulatedPlan

    Raises
    ------
    InputError
        The plan or one of its files does not check (:func:`~piezo_ident.io.plan.load_experiment`), the plan's
        axes are not the device's, or the plan drives an input outside the device's voltage range.
    ModelError
        The device model is incomplete.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    plan_dir = Path(plan_dir)
    plan = read_plan(plan_dir)
    plant = device_from(device, plan.sample_time_s)
    if set(plan.inputs) != set(plant.axes):
        raise InputError(f"the plan in {plan_dir} is for the axes {', '.join(plan.inputs)} but the device has the "
                         f"axes {', '.join(plant.axes)}; make the plan with excite --axes {','.join(plant.axes)}")
    inputs = {}
    for exp in plan.experiments:
        rec = load_experiment(plan_dir, plan, exp, require_outputs=False)
        u = {ax: np.asarray(rec[f"u_{ax}"], dtype=float) for ax in plant.axes}
        for ax in plant.axes:
            lo, hi = plant.limits(ax)
            if u[ax].min() < lo - 1e-9 or u[ax].max() > hi + 1e-9:
                raise InputError(f"{plan_dir / exp.file} drives u_{ax} over [{u[ax].min():g}, {u[ax].max():g}] V, "
                                 f"outside the device's voltage range [{lo:g}, {hi:g}] V; make the plan with "
                                 f"excite --voltage-limits {lo:g} {hi:g}")
        inputs[exp.file] = u
    # every output first, then the writes: a failure of the simulation leaves every file as it was.  The files
    # are played in the plan's order, each starting in the operator states the previous one left behind
    outputs, static, states = {}, {}, {key: p.hysteresis.initial_state for key, p in plant.paths.items()}
    for exp in plan.experiments:
        u = inputs[exp.file]
        played = _with_states(plant, states, {ax: float(u[ax][0]) for ax in plant.axes})
        # each path's hysteresis output once: the static map kept and the measured output made from it
        static[exp.file], states = _hysteresis_outputs(played, u)
        outputs[exp.file] = played.measure(played.through_dynamics(static[exp.file]), rng)
    files = []
    for exp in plan.experiments:
        path = plan_dir / exp.file
        write_outputs(path, {ax: outputs[exp.file][ax] for ax in plant.axes}, compress=compress)
        files.append(path)
    return SimulatedPlan(plan_dir=plan_dir, files=tuple(files), device=plant, total_duration_s=plan.total_duration_s,
                         static_um=static)


def _with_states(plant: Cantilever, states: dict, u0_v: dict) -> Cantilever:
    """The plant with every path's operators in ``states``, at rest at the file's first input.

    The plant's D(s) starts at rest at the hysteresis output of ``initial_state``: the states are first
    brought to rest at ``u0_v`` (a truth file's zeros are at rest at 0 V, not at a unipolar plan's 50 V).
    """
    paths = {}
    for (i, o), p in plant.paths.items():
        h = replace(p.hysteresis, initial_state=states[(i, o)]).at_rest(u0_v[i])
        paths[(i, o)] = replace(p, hysteresis=h)
    return replace(plant, paths=paths)


def _hysteresis_outputs(plant: Cantilever, u: dict) -> tuple[dict, dict]:
    """Each path's hysteresis output over the file (µm, before its D(s), noiseless) and its operator states
    after the file: ``({(in, out): output}, {(in, out): states})``."""
    from piezo_ident.models.hysteresis import delayed
    from piezo_ident.models.play import pi_output

    outputs, states = {}, {}
    for (i, o), p in plant.paths.items():
        h = p.hysteresis
        outputs[(i, o)], states[(i, o)] = pi_output(delayed(np.clip(u[i], *plant.limits(i)), h.delay_samples), h.radii,
                                                    h.weights, h.offset, h.initial_state, return_state=True)
    return outputs, states


def static_map_error(fit, simulated: SimulatedPlan, path: tuple) -> dict:
    """Held-out static-map error of one fitted path against the simulated device's true hysteresis output.

    On the held-out sweep of the path's input (kind ``hysteresis_check``), from the sample where it has wiped
    the operators' memory: the fitted PI model of path ``(in, out)`` against the true static output of
    ``out`` (its own path plus the other input's constant contribution, which the fitted offset carries).

    Parameters
    ----------
    fit : piezo_ident.identify.fit_all.PlanFit
        Fitted from the files ``simulated`` wrote.
    simulated : SimulatedPlan
    path : (str, str)
        ``(input axis, output axis)``.

    Returns
    -------
    dict
        ``rms_um``, ``max_um`` and, in % of the true static range of ``out`` on its own held-out sweep,
        ``rms_pct``, ``max_pct``.
    """
    i, o = path
    checks = {e.axis: e for e in fit.plan.experiments if e.kind == "hysteresis_check"}
    check, own = checks[i], checks[o]
    k0 = int(check.details["memory_wiped_sample"])
    u = fit.recordings[check.file][f"u_{i}"]
    true = sum(out for (a, b), out in simulated.static_um[check.file].items() if b == o)
    err = (fit.hysteresis[path].fitter.model_.output(u) - true)[k0:]
    own_true = sum(out for (a, b), out in simulated.static_um[own.file].items() if b == o)
    span = float(np.ptp(own_true[int(own.details["memory_wiped_sample"]):]))
    rms, peak = float(np.sqrt(np.mean(err ** 2))), float(np.max(np.abs(err)))
    return {"rms_um": rms, "max_um": peak, "rms_pct": 100 * rms / span, "max_pct": 100 * peak / span}
