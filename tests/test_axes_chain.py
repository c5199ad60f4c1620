"""Any number of axes from excite to MODEL.json (issue #20): a single stack and a three-axis stage, end to end.

``excite --axes x`` (or ``x,y,z``) -> ``simulate-plan`` on a simulated device (``tests/_axes_plan_devices.py``) ->
``fit-all``: exit 0, a model of exactly the device's axes, every direct and every cross path fitted, the
stack's 1.1 kHz mode and the stage's cross gains recovered within their standard deviations.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from _axes_plan_devices import STAGE_CROSS, range_um, stack, stage
from piezo_ident.cli.main import main
from piezo_ident.io.files import write_json_atomic


def run(args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def _chain(tmp_path, device, axes: str):
    plan = tmp_path / "plan"
    res = run(["excite", "-o", plan, "--axes", axes, "--duration", "0.25", "--json"])
    assert res.exit_code == 0, res.output
    truth = tmp_path / "truth.json"
    write_json_atomic(truth, device.to_model())
    res = run(["simulate-plan", plan, "--device", truth, "--seed", "3", "--json"])
    assert res.exit_code == 0, res.output
    res = run(["fit-all", plan, "-o", tmp_path / "model.json", "--json"])
    assert res.exit_code == 0, res.output
    return plan, json.loads((tmp_path / "model.json").read_text()), json.loads(res.stdout)


@pytest.mark.slow   # a quarter-length plan of one axis: about 30-100 s on a loaded machine
def test_a_single_stack_from_excite_x_to_a_one_axis_model(tmp_path):
    plan, model, summary = _chain(tmp_path, stack(), "x")
    assert list(model["axes"]) == ["x"] and "coupling" not in model["axes"]["x"]
    assert summary["complete"] and [p["path"] for p in summary["paths"]] == ["x"]
    dyn = model["axes"]["x"]["dynamics"]
    assert dyn["orders"]["poles"] == 3
    true = np.sort_complex(stack().paths[("x", "x")].dynamics.poles)
    got = np.sort_complex(np.array([complex(*p) for p in dyn["poles"]]))
    std = np.array([np.hypot(*s) for s in dyn["uncertainty"]["poles_std"]])[np.argsort(
        np.array([complex(*p) for p in dyn["poles"]]))]
    # every pole (the 1.1 kHz pair and the slow one) within 4 of its standard deviations
    assert np.all(np.abs(got - true) <= 4 * std), (got, true, std)
    assert model["axes"]["x"]["hysteresis"]["validation"]["rms_error_um"] < 1.5 * 0.02   # the sensor noise


def _true_step_gain(plan_dir, device, i: str, o: str) -> float:
    """The static gain K of path (i, o) the step fit estimates, from the true device: the step amplitudes of
    its noiseless hysteresis output at the end of each hold, regressed on the step sizes through zero."""
    from piezo_ident.io.plan import load_experiment, read_plan

    plan = read_plan(plan_dir)
    exp = plan.experiment(f"steps_{i}.csv")
    rec = load_experiment(plan_dir, plan, exp)
    u = rec[f"u_{i}"]
    h = device.paths[(i, o)].hysteresis.at_rest(float(u[0])).output(u)
    hold = int(round(exp.details["hold_s"] / plan.sample_time_s))
    ends = np.flatnonzero(np.diff(u) != 0)        # the last sample before each step
    ends = np.append(ends[1:], u.size - 1)        # ... and the settled end of each level after it
    starts = np.flatnonzero(np.diff(u) != 0)
    assert np.all(ends - starts >= hold - 1)
    du = u[starts + 1] - u[starts]
    dh = h[ends] - h[starts]
    return float(dh @ du / (du @ du))


@pytest.mark.slow   # a quarter-length plan of three axes, nine paths: about 2-4 min on a loaded machine
def test_a_three_axis_stage_gets_all_nine_paths_and_its_cross_gains(tmp_path):
    device = stage()
    plan, model, summary = _chain(tmp_path, device, "x,y,z")
    assert list(model["axes"]) == ["x", "y", "z"]
    assert summary["complete"] and len(summary["paths"]) == 9
    for (i, o), frac in STAGE_CROSS.items():
        sec = model["axes"][o]["coupling"][i]
        assert "negligible" not in sec and {"hysteresis", "dynamics"} <= set(sec), (i, o)
        k, k_std = sec["dynamics"]["static_gain"], sec["dynamics"]["static_gain_std"]
        k_true = _true_step_gain(plan, device, i, o)
        # the cross gain within 4 of its standard deviations (plus 1 % of it: the step fit's K is the settled
        # amplitude of a hysteresis path whose steps do not all settle on the same branch)
        assert abs(k - k_true) <= 4 * k_std + 0.01 * abs(k_true), (i, o, k, k_true, k_std)
        # and its static map: the range of the fitted cross hysteresis over a full swing, against the truth's
        from piezo_ident.models.hysteresis import PIModel

        fitted = range_um(PIModel.from_dict(sec["hysteresis"]))
        true = range_um(device.paths[(i, o)].hysteresis)
        assert abs(fitted - true) <= 0.03 * true, (i, o, fitted, true)
        direct = range_um(device.paths[(o, o)].hysteresis)
        assert abs(fitted / direct - frac) <= 0.03 * frac
