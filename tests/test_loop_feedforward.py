"""Contract version 3, feedforward only (`"feedback": false`): no sensor, e_k = r_k, no internal model.

References: the contract's text on the JSON lists (tests/_loop_reference.py) and scipy's filters;
tolerance 1e-9 (the same operations up to rounding).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from piezo_ident.control.controller import AxisController, Controller, CrossTerm, limits_in_loop
from piezo_ident.errors import ModelError
from piezo_ident.export import export_controller
from piezo_ident.export.harness import CHarness, find_cc
from piezo_ident.simulate.loop import simulate_closed_loop

sys.path.insert(0, str(Path(__file__).parent))
from _axes_devices import TS, full_cross_controller, stage3, steps  # noqa: E402
from _loop_reference import reference_replay  # noqa: E402

CC = find_cc()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler on the PATH")


def feedforward(ctrl: Controller) -> Controller:
    """The controller's IMC controllers and compensators, without internal models and sensor."""
    axes = {name: AxisController(a.compensator, a.voltage_limits_v, a.imc_controller, None,
                                 cross={o: CrossTerm(t.imc_controller, None) for o, t in a.cross.items()},
                                 forward=a.forward)
            for name, a in ctrl.axes.items()}
    return Controller(ctrl.sample_time_s, axes, feedback=False)


def test_feedforward_filters_the_reference_and_ignores_the_sensor():
    plant = stage3()
    ff = feedforward(full_cross_controller(plant))
    assert ff.version == 3 and not ff.feedback
    rng = np.random.default_rng(4)
    r = steps(plant.axes, 1200, rng)
    r["x"][800:] = 60.0                                            # clipping active
    a = simulate_closed_loop(ff, plant, r, rng=np.random.default_rng(1))
    b = simulate_closed_loop(ff, plant, r, rng=np.random.default_rng(2), disturbance={"y": 3.0})
    for ax in plant.axes:
        np.testing.assert_array_equal(a.u[ax], b.u[ax])           # the sensor is not read
        np.testing.assert_array_equal(a.e[ax], a.r[ax])
    assert np.any(a.u["x"] == 10.0)
    # v_a = Q_aa(r_a) + sum_o Q_ao(r_o)
    for ax in plant.axes:
        v = ff.axes[ax].imc_controller.filter(a.r[ax])
        for o, t in ff.axes[ax].cross.items():
            v = v + t.imc_controller.filter(a.r[o])
        np.testing.assert_allclose(a.v[ax], v, rtol=0, atol=1e-9)
    doc = json.loads(json.dumps(ff.to_dict(), default=float))
    assert doc["feedback"] is False and "internal_model" not in doc["axes"]["x"]
    text = reference_replay(doc, a.r, a.m)
    for ax in plant.axes:
        np.testing.assert_allclose(text["u"][ax], a.u[ax], rtol=0, atol=1e-9)


@needs_cc
@pytest.mark.parametrize("with_forward", [False, True])
def test_c_feedforward_equals_python(with_forward, tmp_path):
    plant = stage3()
    ff = feedforward(limits_in_loop(full_cross_controller(plant)) if with_forward else full_cross_controller(plant))
    rng = np.random.default_rng(6)
    r = steps(plant.axes, 1000, rng)
    r["z"][500:] = -50.0
    res = simulate_closed_loop(ff, plant, r, rng=rng)
    assert np.any(res.u["z"] == -10.0)
    export_controller(ff, "c", tmp_path / "d")
    header = (tmp_path / "d" / "piezo_controller.h").read_text()
    assert "#define PIEZO_CONTROLLER_FEEDBACK 0" in header
    u = CHarness.build(tmp_path / "d", cc=CC, extra_flags=("-Wshadow",)).replay(res.r, res.m)
    for ax in plant.axes:
        np.testing.assert_allclose(u[ax], res.u[ax], rtol=0, atol=1e-9, err_msg=ax)
    export_controller(ff, "c", tmp_path / "f", float_type="float")
    CHarness.build(tmp_path / "f", cc=CC, extra_flags=("-Wdouble-promotion", "-Wconversion", "-Wshadow"))


def test_feedforward_files_are_checked(tmp_path):
    plant = stage3()
    fb = full_cross_controller(plant)
    ff = feedforward(fb)
    doc = json.loads(json.dumps(ff.to_dict(), default=float))
    back = Controller.from_dict(doc)
    assert not back.feedback and back.axes["x"].internal_model is None
    with pytest.raises(ModelError, match="version 3"):
        Controller.from_dict(dict(doc, version=2))
    with pytest.raises(ModelError, match="internal_model"):   # a sensor-less file with an internal model
        with_g = json.loads(json.dumps(doc))
        with_g["axes"]["x"]["internal_model"] = {"b": [0.0, 0.1], "a": [1.0, -0.9]}
        Controller.from_dict(with_g)
    with pytest.raises(ModelError, match="internal_model"):   # a feedback file without one
        Controller.from_dict(dict(doc, feedback=True))
    with pytest.raises(ModelError, match="feedback false"):
        Controller(TS, {"x": ff.axes["x"]})
    with pytest.raises(ModelError, match="has an internal model"):
        Controller(TS, {"x": fb.axes["x"]}, feedback=False)
    text = export_controller(ff, "matlab", tmp_path / "ff.m").files[0].read_text()
    assert "piezo_feedback = false;" in text and "internal_model" not in text.split("Ts = ")[1]
