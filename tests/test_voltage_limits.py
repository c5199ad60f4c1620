"""The voltage range of an input is never assumed silently (a unipolar 0..100 V stack).

A unipolar stack fitted without ``--voltage-limits`` used to get no ``voltage_limits`` in MODEL.json and a
fit recording ``[-10, 10]``; synth-imc designed for ±10 V and validate on the device left static errors of
tens of µm, with no warning.  Now: a recording's input beyond the default range with nothing stating the
range is refused (one sentence naming the file, the range seen and the option); a file of a plan takes the
plan's limits (``plan.json`` beside it) and stores them; a stated range the input leaves is warned about;
each fit records the input range it covered, and synth-imc and validate refuse a model whose unstated
limits contradict it (warn for stated ones), validate warns when the controller's limits are not the model's.
"""

from __future__ import annotations

import json
import shutil
import warnings
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from _memory_devices import NOISE_RMS
from piezo_ident.cli.main import main
from piezo_ident.errors import InputError, ModelError, PiezoIdentWarning
from piezo_ident.io.limits import (check_input_range, check_model_limits, limits_contradictions, stated_limits,
                                   warn_controller_limits)
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import Cantilever, PlantPath

TS = 1e-3
#: a made-up unipolar stack: radii up to 36 V of a 0..100 V amplifier, one pole at 400 rad/s
STACK = PIModel(radii=[0.0, 6.0, 15.0, 26.0, 36.0], weights=[0.3, 0.06, 0.04, 0.03, 0.02], offset=-2.0)
POLE = Dynamics(zeros=[], poles=[-400.0])


def _measure(u, seed):
    from scipy.signal import lfilter

    b, a = POLE.sensor_tf(TS)
    h = STACK.at_rest(float(u[0])).output(u)
    y = lfilter(b, a, h - h[0]) + h[0]
    return y + np.random.default_rng(seed).normal(0.0, 0.005, u.size)


def _write(path, u, y):
    pd.DataFrame({"t": np.arange(u.size) * TS, "u_y": u, "y": y}).to_csv(path, index=False)
    return path


@pytest.fixture
def files(tmp_path):
    t = np.arange(6000) * TS
    sine = 50.0 - 50.0 * np.cos(2 * np.pi * 1.0 * t)                  # 0 .. 100 V, from rest at 0 V
    steps = np.repeat([0.0, 50.0, 90.0, 20.0, 70.0, 5.0], 600)
    return {"sine": _write(tmp_path / "sine.csv", sine, _measure(sine, 1)),
            "steps": _write(tmp_path / "steps.csv", steps, _measure(steps, 2)), "dir": tmp_path}


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _one_sentence(output: str) -> str:
    lines = [ln for ln in output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "Traceback" not in output, output
    return lines[0]


# --------------------------------------------------------------------------- the fits

@pytest.mark.parametrize("command,data,top", [("fit-hysteresis", "sine", 100), ("fit-dynamics", "steps", 90)])
def test_an_input_beyond_the_default_range_with_nothing_stating_it_is_refused(files, command, data, top):
    model = files["dir"] / "model.json"
    extra = ["--operators", "5"] if command == "fit-hysteresis" else []
    res = _run(command, files[data], "--axis", "y", "-o", model, *extra)
    assert res.exit_code == 2
    line = _one_sentence(res.output)
    assert f"recording {data}.csv: the input u_y goes from 0 to {top} V, outside the default range of -10 to 10 V" in line
    assert f"give it with --voltage-limits LO HI (for example --voltage-limits 0 {top})" in line
    assert not model.exists()


def test_given_limits_are_stored_and_the_fits_record_their_input_range(files):
    model = files["dir"] / "model.json"
    res = _run("fit-dynamics", files["steps"], "--axis", "y", "-o", model, "--voltage-limits", "0", "100")
    assert res.exit_code == 0, res.output
    res = _run("fit-hysteresis", files["sine"], "--axis", "y", "-o", model, "--operators", "5")
    assert res.exit_code == 0, res.output                       # the model file's limits now state the range
    doc = json.loads(model.read_text())
    ax = doc["axes"]["y"]
    assert ax["voltage_limits"] == [0.0, 100.0]
    assert ax["dynamics"]["input_range_v"] == [0.0, 90.0]
    assert ax["hysteresis"]["input_range_v"] == [pytest.approx(0.0, abs=1e-9), pytest.approx(100.0)]
    assert ax["hysteresis"]["fit"]["settings"]["voltage_limits_v"] == [0.0, 100.0]
    assert ax["hysteresis"]["fit"]["voltage_limits_from"] == "model"
    check_model_limits(doc, "y")                                # consistent: no error, no warning


def test_an_input_beyond_a_stated_range_is_warned_about(files):
    model = files["dir"] / "model.json"
    res = _run("fit-hysteresis", files["sine"], "--axis", "y", "-o", model, "--operators", "5",
               "--voltage-limits", "0", "60")
    assert res.exit_code == 0, res.output
    assert ("warning: recording sine.csv: the input u_y goes from 0 to 100 V, outside the range of 0 to 60 V "
            "stated by --voltage-limits") in res.output


def test_the_library_refuses_and_warns_with_the_same_sentences():
    u = np.linspace(0.0, 100.0, 50)
    with pytest.raises(InputError, match=r"^rec\.csv: the input u_y goes from 0 to 100 V, outside the default"):
        check_input_range(u, stated_limits("rec.csv", "y"), recording="rec.csv", column="u_y")
    with pytest.warns(PiezoIdentWarning, match="stated by the model file m.json"):
        check_input_range(u, stated_limits("rec.csv", "y", model_doc={"axes": {"y": {"voltage_limits": [0, 50]}}},
                                           model_name="m.json"), recording="rec.csv", column="u_y")
    # within 1 % of the span outside the range (rounding, a measured input's noise) is inside
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_input_range(np.linspace(-10.1, 10.1, 50), stated_limits("rec.csv", "y"), recording="r", column="u_y")
    # the order: given, then the model file, then the plan, then the default
    doc = {"axes": {"y": {"voltage_limits": [0, 50]}}}
    assert stated_limits("r.csv", "y", given=(0, 120), model_doc=doc).limits_v == (0.0, 120.0)
    assert stated_limits("r.csv", "y", model_doc=doc).source == "model"
    assert stated_limits("r.csv", "z", model_doc=doc).source == "default"
    with pytest.raises(InputError, match="--voltage-limits must be finite with LOW < HIGH"):
        stated_limits("r.csv", "y", given=(10, 0))


# --------------------------------------------------------------------------- synth-imc and validate

def _model(limits=None, with_range=True):
    sec = STACK.to_dict()
    if with_range:
        sec["input_range_v"] = [0.0, 100.0]
    ax = {"hysteresis": sec, "dynamics": POLE.to_dict()}
    if limits is not None:
        ax["voltage_limits"] = list(limits)
    return {"schema": "piezo-ident/model", "version": 1, "axes": {"y": ax, "z": json.loads(json.dumps(ax))}}


def test_synth_imc_refuses_unstated_limits_that_contradict_the_fits():
    from piezo_ident.control.imc.synthesis import synthesize_controller

    with pytest.raises(ModelError, match=r"^axes\.y\.hysteresis was fitted on inputs from 0 to 100 V, outside "
                                         r"axis y, which states no voltage limits \(so -10 to 10 V is assumed\)"):
        synthesize_controller(_model(), 0.02, sample_time_s=TS, axes=("y",))
    # a model file written before the fits recorded their range: the radii say it (36 V of a ±10 V range)
    with pytest.raises(ModelError, match=r"radii up to 36 V, so it was fitted on inputs spanning at least 72 V"):
        check_model_limits(_model(with_range=False), "y")
    # stated limits narrower than the data: the user may mean it; said, not refused
    with pytest.warns(PiezoIdentWarning, match=r"outside the voltage limits of axis y, 0 to 60 V"):
        check_model_limits(_model(limits=(0, 60)), "y")
    assert limits_contradictions(_model(limits=(0, 100)), "y") == []


def test_validate_refuses_the_same_and_warns_when_the_controller_has_other_limits():
    from piezo_ident.control.imc.synthesis import synthesize_controller
    from piezo_ident.simulate.validate import validate_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        ctrl = synthesize_controller(_model(limits=(0, 100)), 0.02, sample_time_s=TS).controller
    assert ctrl.axes["y"].voltage_limits_v == (0.0, 100.0)
    with pytest.raises(ModelError, match="which states no voltage limits"):
        validate_controller(ctrl, _model())
    with pytest.warns(PiezoIdentWarning, match=r"the controller clips axis y to -10 to 10 V but the model's "
                                               r"amplifier range is 0 to 100 V"):
        warn_controller_limits({"y": (-10.0, 10.0)}, {"y": (0.0, 100.0)})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_controller_limits({"y": (0.0, 100.0)}, {"y": (0.0, 100.0)})


# --------------------------------------------------------------------------- a plan's files

@pytest.mark.slow
def test_a_plan_file_takes_the_plans_limits_and_fits_the_same_alone_with_them(tmp_path):
    """excite --voltage-limits 0 100, played on a unipolar device: in the plan, the limits come from plan.json;
    the same file alone is refused without --voltage-limits and fits the same with them (the memory the
    sweep starts with is handled from the data, plan.json or not)."""
    from piezo_ident.simulate.plan import simulate_plan
    from piezo_ident.simulate.plant import paper_cantilever

    base = paper_cantilever()
    paths = {}
    for key, p in base.paths.items():
        h = p.hysteresis
        paths[key] = PlantPath(replace(h, radii=h.radii * 5, weights=h.weights / 5,
                                       initial_state=h.initial_state * 5), p.dynamics)
    device = Cantilever(paths=paths, sample_time_s=2e-4, voltage_limits_v=(0.0, 100.0))
    plan_dir = tmp_path / "plan"
    res = _run("excite", "-o", plan_dir, "--voltage-limits", "0", "100", "--axes", "y,z", "--duration", "short")
    assert res.exit_code == 0, res.output
    simulate_plan(plan_dir, device, np.random.default_rng(0))
    model = tmp_path / "model.json"
    res = _run("fit-dynamics", plan_dir / "steps_y.csv", "--axis", "y", "-o", model, "--zeros", "2", "--poles", "2")
    assert res.exit_code == 0, res.output
    assert json.loads(model.read_text())["axes"]["y"]["voltage_limits"] == [0.0, 100.0]
    dyn_only = tmp_path / "dynamics.json"
    shutil.copy(model, dyn_only)
    res = _run("fit-hysteresis", plan_dir / "hysteresis_y.csv", "--axis", "y", "-o", model)
    assert res.exit_code == 0, res.output
    in_plan = json.loads(model.read_text())["axes"]["y"]["hysteresis"]
    # alone: no plan.json beside it, and a model file without limits
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(plan_dir / "hysteresis_y.csv", alone / "hysteresis_y.csv")
    doc = json.loads(dyn_only.read_text())
    doc["axes"]["y"].pop("voltage_limits")
    dyn_only.write_text(json.dumps(doc))
    res = _run("fit-hysteresis", alone / "hysteresis_y.csv", "--axis", "y", "-o", dyn_only)
    assert res.exit_code == 2 and "--voltage-limits LO HI (for example --voltage-limits 0 100)" in res.output
    res = _run("fit-hysteresis", alone / "hysteresis_y.csv", "--axis", "y", "-o", dyn_only, "--voltage-limits", "0", "100")
    assert res.exit_code == 0, res.output
    by_itself = json.loads(dyn_only.read_text())["axes"]["y"]["hysteresis"]
    for sec in (in_plan, by_itself):
        assert sec["delay_samples"] == 0 and sec["metrics"]["rms_error_um"] <= 1.1 * NOISE_RMS
        assert sec["fit"]["memory"]["initial_state"] == "estimated per operator"
    assert by_itself["weights"] == pytest.approx(in_plan["weights"], rel=1e-9)


def test_each_axis_rests_and_steps_on_its_own_amplifier():
    """A model whose y amplifier is 0..100 V and z's +-10 V: validate's plant rests every path at the operating
    voltage of its input axis (50 V into y's paths, 0 V into z's), the static rest, the reach, the span and the
    report say each axis's range."""
    from piezo_ident.report.validation import _limits_text
    from piezo_ident.simulate.experiments import reachable_um, rest_um
    from piezo_ident.simulate.plant import paper_cantilever
    from piezo_ident.simulate.tracking import span_um
    from piezo_ident.simulate.validate import build_plant

    doc = paper_cantilever().to_model()
    doc["axes"]["y"]["voltage_limits"] = [0.0, 100.0]
    plant = build_plant(doc, 2e-4)
    assert plant.limits("y") == (0.0, 100.0) and plant.limits("z") == (-10.0, 10.0)
    truth = paper_cantilever()
    for (i, o), path in plant.paths.items():
        u_op = 50.0 if i == "y" else 0.0
        assert np.allclose(path.hysteresis.initial_state, truth.paths[(i, o)].hysteresis.at_rest(u_op).initial_state)
    rest = rest_um(plant)
    for o in ("y", "z"):
        want = sum(float(truth.paths[(i, o)].hysteresis.output(np.array([50.0 if i == "y" else 0.0]),
                                                                apply_delay=False)[0])
                   for i in ("y", "z") if (i, o) in truth.paths)
        assert rest[o] == pytest.approx(want, rel=1e-12)
    h_y = truth.direct("y").hysteresis
    assert reachable_um(plant, "y") == pytest.approx(
        float(np.diff(h_y.output(np.array([50.0, 100.0]), apply_delay=False))[0]), rel=1e-9)
    assert span_um(plant, "z") == pytest.approx(span_um(truth, "z"), rel=1e-12)
    assert _limits_text(plant, ("y", "z")) == "y 0 to 100 V, z -10 to 10 V"
    assert _limits_text(truth, ("y", "z")) == "-10 to 10 V"
