"""Identify a device from the recordings of a plan with the fits as they are today (issue #14, phase 1).

This is the order and the rules ``fit-all`` (phase 2) will follow, written with the public functions of the
fits so that the tests can show the plan carries the identification:

1. dynamics of every path from ``steps_<in>.csv`` (:func:`fit_step_dynamics`; a direct path takes the orders
   its higher-order check suggests, a cross path chooses them by BIC);
2. hysteresis of every path from ``hysteresis_<in>.csv`` with those dynamics accounted for, from the sample
   where the sweep has wiped the operators' memory (``details.memory_wiped_s``), validated on
   ``hysteresis_<in>_check.csv``; when D(s) has more poles than the hysteresis fit takes (2), its real poles
   alone (the slowest two) stand in for it: the sweep is far below any faster mode;
3. the initial state of each direct hysteresis is the one at rest at the operating voltage after the sweep
   (the state at the file's first sample is not identifiable once the memory is wiped).
"""

from __future__ import annotations

import copy
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from piezo_ident.errors import ModelError
from piezo_ident.identify.dynamics import fit_step_dynamics
from piezo_ident.identify.hysteresis import fit_axis_hysteresis
from piezo_ident.io.modelfile import load_model, update_model
from piezo_ident.io.plan import read_plan
from piezo_ident.io.recording import load_axis_data
from piezo_ident.models.dynamics import Dynamics

#: poles the hysteresis fit accepts in the D(s) it accounts for (its sensor filter has at most 4 coefficients)
HYSTERESIS_FIT_MAX_POLES = 2


@dataclass
class PlanFits:
    """The fits made from a plan's recordings, keyed by path ``(input axis, output axis)``."""

    model_path: Path
    dynamics: dict = field(default_factory=dict)          # {(in, out): DynamicsFitResult}
    hysteresis: dict = field(default_factory=dict)        # {(in, out): AxisHysteresisFit}
    warnings: list = field(default_factory=list)

    @property
    def model(self) -> dict:
        return load_model(self.model_path)


def _dynamics(data, coupling: bool):
    fit = fit_step_dynamics([data], coupling=coupling)
    if not coupling and "order_check" in fit.section:
        z, p = fit.section["order_check"]["suggested"]
        fit = fit_step_dynamics([data], n_zeros=z, n_poles=p)
    return fit


def _slow_part(section: dict) -> dict:
    """A dynamics section with D(s) cut to its slowest real poles (no zeros), D(0) = 1 kept."""
    d = Dynamics.from_dict(section)
    real = sorted((p for p in d.poles if abs(p.imag) <= 1e-9 * abs(p)), key=abs)[:HYSTERESIS_FIT_MAX_POLES]
    return dict(section, **Dynamics(zeros=[], poles=real).to_dict())


def identify(plan_dir: str | Path, work_dir: str | Path, paths=(("y", "y"), ("z", "z"))) -> PlanFits:
    """Fit the given paths from a recorded plan into ``work_dir/model.json`` (rules in the module docstring)."""
    plan_dir, work_dir = Path(plan_dir), Path(work_dir)
    plan = read_plan(plan_dir)
    fits = PlanFits(model_path=work_dir / "model.json")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i, o in paths:
            coupling = i != o
            data = load_axis_data(plan_dir / f"steps_{i}.csv", o, from_axis=i if coupling else None)
            fit = _dynamics(data, coupling)
            update_model(fits.model_path, o, "dynamics", fit.section, coupling_from=i if coupling else None)
            fits.dynamics[(i, o)] = fit
        for i, o in paths:
            coupling = i != o
            sweep = plan.experiment(f"hysteresis_{i}.csv")
            kw = dict(from_axis=i if coupling else None, validate_path=plan_dir / f"hysteresis_{i}_check.csv",
                      start_s=sweep.details["memory_wiped_s"])
            try:
                fit = fit_axis_hysteresis(plan_dir / sweep.file, o, model_path=fits.model_path, **kw)
            except ModelError:
                reduced = copy.deepcopy(fits.model)
                holder = reduced["axes"][o] if not coupling else reduced["axes"][o]["coupling"][i]
                holder["dynamics"] = _slow_part(holder["dynamics"])
                side = work_dir / f"model_slow_{i}{o}.json"
                side.write_text(json.dumps(reduced))
                fit = fit_axis_hysteresis(plan_dir / sweep.file, o, model_path=side, **kw)
            section = dict(fit.section)
            if not coupling:
                op = plan.operating_voltage_v[o]
                section["initial_state"] = [float(op)] * len(section["radii"])
            update_model(fits.model_path, o, "hysteresis", section, coupling_from=i if coupling else None)
            fits.hysteresis[(i, o)] = fit
    fits.warnings = [str(w.message) for w in caught]
    return fits


def static_map_error(fits: PlanFits, sim, plan, path) -> dict:
    """Held-out static-map error of one path: its fitted PI model against the device's true hysteresis output.

    On ``hysteresis_<in>_check.csv`` from the sample where its sweep has wiped the operators' memory, the
    fitted model of path ``(in, out)`` against the true static output of ``out`` (its own path plus the other
    input's constant contribution, which the fitted offset carries), in µm and in % of the true static range
    of ``out`` on its own held-out sweep.
    """
    i, o = path
    check = plan.experiment(f"hysteresis_{i}_check.csv")
    k0 = check.details["memory_wiped_sample"]
    u = check.inputs[i]
    true = sum(out for (a, b), out in sim.static_um[check.file].items() if b == o)
    fitted = fits.hysteresis[path].fitter.model_.output(u)
    err = (fitted - true)[k0:]
    own = plan.experiment(f"hysteresis_{o}_check.csv")
    own_true = sum(out for (a, b), out in sim.static_um[own.file].items() if b == o)
    span = float(np.ptp(own_true[own.details["memory_wiped_sample"]:]))
    return {"rms_um": float(np.sqrt(np.mean(err ** 2))), "max_um": float(np.max(np.abs(err))),
            "rms_pct": float(100 * np.sqrt(np.mean(err ** 2)) / span),
            "max_pct": float(100 * np.max(np.abs(err)) / span)}
