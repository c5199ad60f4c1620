"""A creeping device (1 % of the step per decade, 0.1 s to 100 s): the IMC loop and the feedforward-only controller."""

import numpy as np
import pytest

from piezo_ident.control.feedforward import design_feedforward
from piezo_ident.models.creep import per_decade
from piezo_ident.simulate.experiments import step_experiment
from piezo_ident.simulate.metrics import step_metrics
from piezo_ident.simulate.creep import creeping_plant
from piezo_ident.simulate.plant import paper_cantilever

CREEP = per_decade(0.01)


def creeping(plant, creep):
    return creeping_plant(plant, creep)


@pytest.fixture(scope="module")
def device():
    return paper_cantilever()


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_imc_loop_at_20_ms_settles_and_holds_on_a_creeping_device(device):
    from piezo_ident.control.imc.synthesis import synthesize_controller

    ctrl = synthesize_controller(device.to_model(), 0.02).controller
    exp = step_experiment(ctrl, creeping(device, CREEP), "y", 20.0, duration_s=3.0, step_time_s=0.01)
    m = step_metrics(exp.result, exp.events[0], band=0.10)
    assert m.settling_time_s <= 0.02
    assert abs(m.static_error_um) <= 0.010
    y = exp.result.y_true["y"]
    k0 = int(round(0.01 / device.sample_time_s))
    after = y[k0 + int(0.05 / device.sample_time_s):] - y[0] - 20.0
    assert np.max(np.abs(after)) <= 0.010       # the creep's error is rejected while it is fastest


def test_feedforward_only_holds_a_20_um_step_within_30_nm_from_1_to_60_s(device):
    ts = device.sample_time_s
    model = device.to_model()
    for a in ("y", "z"):
        model["axes"][a]["creep"] = CREEP.to_dict()
    ff = design_feedforward(model, 0.02)
    doc = ff.to_dict()
    assert doc["version"] == 3 and doc["feedback"] is False and "internal_model" not in doc["axes"]["y"]
    assert all(len(row) == 6 for row in doc["axes"]["y"]["imc_controller"]["sos"])
    plant = creeping(device, CREEP)

    def hold_error(ctrl):
        # the contract's loop with feedback false, on the device creeping exactly (D(s) C(s))
        exp = step_experiment(ctrl, plant, "y", 20.0, duration_s=61.0, step_time_s=0.5)
        y, r = exp.result.y_true["y"], exp.result.r["y"]
        t = (np.arange(y.size) - int(round(0.5 / ts))) * ts
        hold = (t >= 1.0) & (t <= 60.0)
        return np.max(np.abs((y - y[0]) - (r - r[0]))[hold])

    assert hold_error(ff) <= 0.030
    # and without the creep inverse it misses by far
    assert hold_error(design_feedforward(device.to_model(), 0.02)) > 0.3


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_internal_model_with_the_creep_cancels_it(device):
    from piezo_ident.control.feedforward import with_creep
    from piezo_ident.control.imc.synthesis import synthesize_controller

    model = device.to_model()
    plain = synthesize_controller(model, 0.02).controller
    for a in ("y", "z"):
        model["axes"][a]["creep"] = CREEP.to_dict()
    ctrl = with_creep(plain, model)
    assert ctrl.version == 3 and ctrl.axes["y"].internal_model.is_strictly_causal
    assert with_creep(plain, device.to_model()) is plain
    nominal = step_experiment(plain, device, "y", 20.0, duration_s=3.0, step_time_s=0.01).result.y_true["y"]
    exp = step_experiment(ctrl, creeping(device, CREEP), "y", 20.0, duration_s=3.0, step_time_s=0.01)
    y = exp.result.y_true["y"]
    # the loop on the creeping device is the nominal loop on the device without creep, to 1 nm
    assert np.max(np.abs((y - y[0]) - (nominal - nominal[0]))) < 1e-3
    m = step_metrics(exp.result, exp.events[0], band=0.10)
    assert m.settling_time_s <= 0.02 and abs(m.static_error_um) < 1e-6


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_synth_imc_writes_the_creep_into_the_internal_model(device, tmp_path):
    import json

    from click.testing import CliRunner

    from piezo_ident.cli.main import main
    from piezo_ident.io.files import write_json_atomic

    model = device.to_model()
    for a in ("y", "z"):
        model["axes"][a]["creep"] = CREEP.to_dict()
    write_json_atomic(tmp_path / "model.json", model)
    res = CliRunner().invoke(main, ["synth-imc", str(tmp_path / "model.json"), "--settling-time", "0.02",
                                    "-o", str(tmp_path / "c.json")])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "c.json").read_text())
    assert doc["version"] == 3 and "sos" in doc["axes"]["y"]["internal_model"]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_synth_imc_design_feedforward_writes_a_feedback_false_controller(device, tmp_path):
    import json

    from click.testing import CliRunner

    from piezo_ident.cli.main import main
    from piezo_ident.control.controller import load_controller
    from piezo_ident.io.files import write_json_atomic

    model = device.to_model()
    for a in ("y", "z"):
        model["axes"][a]["creep"] = CREEP.to_dict()
    write_json_atomic(tmp_path / "model.json", model)
    res = CliRunner().invoke(main, ["synth-imc", str(tmp_path / "model.json"), "--settling-time", "0.02",
                                    "--design", "feedforward", "-o", str(tmp_path / "ff.json"), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "ff.json").read_text())
    assert doc["version"] == 3 and doc["feedback"] is False
    assert "sos" in doc["axes"]["y"]["imc_controller"] and "internal_model" not in doc["axes"]["y"]
    assert load_controller(tmp_path / "ff.json").feedback is False
    assert json.loads(res.output.strip().splitlines()[-1])["feedback"] is False


def test_creeping_plant_from_a_model_document(device):
    model = device.to_model()
    model["axes"]["y"]["creep"] = CREEP.to_dict()
    p = creeping_plant(device, model)
    assert p.paths[("y", "y")].dynamics.poles.size == device.paths[("y", "y")].dynamics.poles.size + 7
    assert p.paths[("z", "z")] is device.paths[("z", "z")]
    w = p.paths[("y", "y")].hysteresis.weights / device.paths[("y", "y")].hysteresis.weights
    assert np.allclose(w, CREEP.static_factor)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_validate_runs_the_device_with_the_models_creep(device):
    from piezo_ident.control.feedforward import with_creep
    from piezo_ident.control.imc.synthesis import synthesize_controller
    from piezo_ident.simulate.validate import validate_controller

    model = device.to_model()
    for a in ("y", "z"):
        model["axes"][a]["creep"] = CREEP.to_dict()
    plain = synthesize_controller(device.to_model(), 0.02).controller
    ctrl = with_creep(plain, model)                 # what synth-imc writes for a model with creep
    res = validate_controller(ctrl, model)
    assert res.creep_axes == ("y", "z") and res.to_dict()["creep_simulated"] == ["y", "z"]
    # the simulated device creeps: each path's D(s) carries the creep's slow poles
    poles = res.plant.paths[("y", "y")].dynamics.poles
    for tau in CREEP.time_constants_s:
        assert np.min(np.abs(poles + 1.0 / tau)) <= 1e-9 / tau
    assert res.passed, res.reasons
    ms = [m for name, group in res.metrics.items() for m in group]
    # every step and disturbance settles within the spec's 10 % tolerance, static error within 10 nm
    # (measured: 20.2 ms, 4.5 nm with the sensor's 20 nm noise)
    assert max(m.settling_time_s for m in ms) <= 0.022
    assert max(abs(m.static_error_um) for m in ms) <= 0.010
    # with the creep-free internal model the creep shows in validate (6.7 nm of static error without sensor
    # noise, against 0.02 nm with the creep in the internal model)
    ideal = validate_controller(ctrl, model, ideal_sensor=True)
    blind = validate_controller(plain, model, ideal_sensor=True)
    err = [max(abs(m.static_error_um) for g in r.metrics.values() for m in g) for r in (ideal, blind)]
    assert err[0] <= 1e-3 and err[1] >= 3e-3, err
