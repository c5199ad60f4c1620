"""The C and MATLAB exports of one and three axes (all six cross terms) against the Python loop.

The C double build runs the lines of piezo_ident.control.realtime in their order: equal to the closed-loop
simulation's voltages to 1e-9 V (measured: a few 1e-15, rounding only), on the simulation's own sensor
samples.  The float build compiles with the strictest flags.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from piezo_ident.control.controller import Controller
from piezo_ident.export import export_controller
from piezo_ident.export.harness import CHarness, find_cc
from piezo_ident.simulate.loop import simulate_closed_loop
from piezo_ident.simulate.plant import Cantilever, paper_cantilever

sys.path.insert(0, str(Path(__file__).parent))
from _axes_devices import TS, axis_controller, full_cross_controller, stage3, steps  # noqa: E402

CC = find_cc()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler on the PATH")
FLOAT_FLAGS = ("-Wdouble-promotion", "-Wconversion", "-Wshadow")


def one_axis():
    plant = Cantilever(paths={("x", "x"): paper_cantilever().direct("y")}, sample_time_s=TS)
    return plant, Controller(TS, {"x": axis_controller(plant, "x", limits=(-10.0, 8.0))})


def three_axes():
    plant = stage3()
    return plant, full_cross_controller(plant)


@needs_cc
@pytest.mark.parametrize("device", [one_axis, three_axes])
def test_c_equals_the_python_loop(device, tmp_path):
    plant, ctrl = device()
    rng = np.random.default_rng(11)
    r = steps(plant.axes, 1500, rng)
    r[plant.axes[0]][1000:] = 40.0                                 # the voltage limit is reached
    res = simulate_closed_loop(ctrl, plant, r, rng=rng)
    assert np.any(res.u[plant.axes[0]] == ctrl.axes[plant.axes[0]].voltage_limits_v[1])
    export_controller(ctrl, "c", tmp_path / "d")
    u = CHarness.build(tmp_path / "d", cc=CC, extra_flags=("-Wshadow",)).replay(res.r, res.m)
    assert set(u) == set(plant.axes)
    for ax in plant.axes:
        np.testing.assert_allclose(u[ax], res.u[ax], rtol=0, atol=1e-9, err_msg=ax)
    export_controller(ctrl, "c", tmp_path / "f", float_type="float")
    uf = CHarness.build(tmp_path / "f", cc=CC, extra_flags=FLOAT_FLAGS).replay(res.r, res.m)
    for ax in plant.axes:      # single precision: within 1 % of the voltage range over 0.3 s
        assert np.max(np.abs(uf[ax] - res.u[ax])) < 0.01 * np.ptp(ctrl.axes[ax].voltage_limits_v), ax


def test_matlab_script_of_three_axes_names_every_cross_term(tmp_path):
    plant, ctrl = three_axes()
    text = export_controller(ctrl, "matlab", tmp_path / "stage.m").files[0].read_text()
    for a in plant.axes:
        for o in plant.axes:
            if o != a:
                b0 = float(ctrl.axes[a].cross[o].imc_controller.b[0])
                assert f"piezo_{a}.cross.{o}.imc_controller.b = [{b0!r}" in text
                assert f"Ghat_{a}_from_{o} = tf(" in text
    assert "piezo_x.compensator.radii" in text and "Ts = 0.0002;" in text


def test_schema_takes_any_axis_names_and_refuses_others(tmp_path):
    from piezo_ident.errors import ModelError

    plant, ctrl = three_axes()
    doc = ctrl.to_dict()
    back = Controller.from_dict(doc)
    assert list(back.axes) == ["x", "y", "z"] and set(back.axes["z"].cross) == {"x", "y"}
    bad = dict(doc, axes={"1x" if k == "x" else k: v for k, v in doc["axes"].items()})
    with pytest.raises(ModelError):
        Controller.from_dict(bad)
