"""Axes as data in the real-time loop: one axis, three axes with all six cross terms, the paper's two unchanged.

The reference is tests/_loop_reference.py (the contract's lines and the plant, written from their text,
for any number of axes).  Tolerance 1e-9 µm / V: the same operations, measured a few 1e-15.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from piezo_ident.control.controller import AxisController, Controller
from piezo_ident.errors import InputError, ModelError
from piezo_ident.simulate.loop import simulate_closed_loop
from piezo_ident.simulate.plant import Cantilever, paper_cantilever

sys.path.insert(0, str(Path(__file__).parent))
from _axes_devices import TS, axis_controller, full_cross_controller, stage3, steps  # noqa: E402
from _loop_reference import reference_loop, reference_replay  # noqa: E402

DATA = Path(__file__).parent / "data"


def test_one_axis_controller_and_plant():
    base = paper_cantilever()
    plant = Cantilever(paths={("x", "x"): base.direct("y")}, sample_time_s=TS, quantum_um=0.0)
    assert plant.axes == ("x",) and plant.noise_std_um == {"x": 0.02}
    ctrl = Controller(TS, {"x": axis_controller(plant, "x", limits=(-10.0, 9.0))})
    rng = np.random.default_rng(2)
    r = steps(("x",), 1500, rng)
    r["x"][900:] = 35.0                                          # beyond the range: the limit is reached
    noise = rng.standard_normal((1500, 1)) * 0.02
    res = simulate_closed_loop(ctrl, plant, r, noise_um=noise)
    assert res.axes == ("x",) and np.max(res.u["x"]) == 9.0
    ref = reference_loop(plant, ctrl, r["x"][:, None], np.zeros((1500, 1)), noise, 0.0)
    for name in ("m", "y_true", "v", "u", "yhat", "e"):
        np.testing.assert_allclose(getattr(res, name)["x"], ref[name][:, 0], rtol=0, atol=1e-9, err_msg=name)
    # an (N,) array is the reference of the one axis
    again = simulate_closed_loop(ctrl, plant, r["x"], noise_um=noise)
    np.testing.assert_array_equal(again.u["x"], res.u["x"])
    # a settled step on the one axis
    calm = simulate_closed_loop(ctrl, plant, {"x": np.full(800, 12.0)})
    assert abs(calm.y_true["x"][-1] - 12.0) < 1e-3


def test_three_axes_with_all_six_cross_terms_match_the_reference():
    plant = stage3()
    ctrl = full_cross_controller(plant)
    assert ctrl.version == 2 and sum(len(a.cross) for a in ctrl.axes.values()) == 6
    rng = np.random.default_rng(7)
    n = 1200
    r = steps(plant.axes, n, rng)
    d = {"y": np.where(np.arange(n) > 700, 1.0, 0.0)}
    noise = rng.standard_normal((n, 3)) * 0.02
    res = simulate_closed_loop(ctrl, plant, r, disturbance=d, noise_um=noise)
    assert res.axes == ("x", "y", "z")
    cols = lambda sig: np.stack([sig[ax] for ax in plant.axes], axis=1)  # noqa: E731
    ref = reference_loop(plant, ctrl, cols(res.r), cols(res.d), noise, 0.0)
    for name in ("m", "y_true", "v", "u", "yhat", "e"):
        np.testing.assert_allclose(cols(getattr(res, name)), ref[name], rtol=0, atol=1e-9, err_msg=name)
    # Controller.replay runs the same lines; the contract's text on the JSON document agrees
    rep = ctrl.replay(res.r, res.m)
    doc = json.loads(json.dumps(ctrl.to_dict(), default=float))
    text = reference_replay(doc, res.r, res.m)
    for name in ("v", "u", "yhat", "e"):
        for ax in plant.axes:
            np.testing.assert_array_equal(rep[name][ax], getattr(res, name)[ax])
            np.testing.assert_allclose(text[name][ax], rep[name][ax], rtol=0, atol=1e-9, err_msg=f"{name} {ax}")
    # every cross term matters: dropping one changes the voltages
    fewer = Controller(TS, {ax: (AxisController(a.compensator, a.voltage_limits_v, a.imc_controller, a.internal_model,
                                                cross={o: t for o, t in a.cross.items() if o != "x"})
                                 if ax == "z" else a) for ax, a in ctrl.axes.items()})
    assert np.max(np.abs(fewer.replay(res.r, res.m)["u"]["z"] - rep["u"]["z"])) > 1e-3


def test_axis_order_is_the_plants_and_names_are_free():
    plant = stage3()
    ctrl = full_cross_controller(plant)
    renamed = {"x": "a1", "y": "a2", "z": "a3"}
    plant2 = Cantilever(paths={(renamed[i], renamed[o]): p for (i, o), p in plant.paths.items()}, sample_time_s=TS,
                        noise_std_um={renamed[k]: v for k, v in plant.noise_std_um.items()}, quantum_um=0.0)
    ctrl2 = Controller(TS, {renamed[ax]: AxisController(a.compensator, a.voltage_limits_v, a.imc_controller,
                                                        a.internal_model,
                                                        cross={renamed[o]: t for o, t in a.cross.items()})
                            for ax, a in ctrl.axes.items()})
    r = steps(plant.axes, 400, np.random.default_rng(1))
    a = simulate_closed_loop(ctrl, plant, r)
    b = simulate_closed_loop(ctrl2, plant2, {renamed[ax]: x for ax, x in r.items()})
    for ax in plant.axes:
        np.testing.assert_array_equal(a.u[ax], b.u[renamed[ax]])


def test_paper_two_axis_loop_unchanged():
    """The paper's 2x2 IMC on the embedded device: the outputs the kernel gave before axes became data.

    Measured on the development machine: bit-identical (all 80 arrays of four designs); the tolerance
    1e-12 µm / V leaves room for another CPU's last bit only."""
    ref = json.loads((DATA / "paper_v2_loop.json").read_text())
    ctrl = Controller.from_dict(ref["controller"])
    n, every = ref["n"], ref["every"]
    k = np.arange(n)
    r = {"y": np.where(k < 40, 0.0, np.where(k < 2300, 23.0, 4.0)),
         "z": np.where(k < 500, 0.0, np.where(k < 3900, 11.0, -3.0))}
    dist = {"y": np.where(k >= 5000, 1.0, 0.0), "z": np.where(k >= 4100, 1.5, 0.0)}
    res = simulate_closed_loop(ctrl, paper_cantilever(TS), r, disturbance=dist, rng=np.random.default_rng(ref["seed"]))
    for ax in ("y", "z"):
        np.testing.assert_allclose(res.u[ax][::every], ref["u"][ax], rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.y_true[ax][::every], ref["y_true"][ax], rtol=0, atol=1e-12)


def test_axis_names_and_mismatches_are_refused():
    plant = stage3()
    ctrl = full_cross_controller(plant)
    with pytest.raises(ModelError, match="axis name"):
        Controller(TS, {"1x": ctrl.axes["x"]})
    with pytest.raises(ModelError, match="axis name"):
        Cantilever(paths={("x-1", "x-1"): plant.direct("x")})
    with pytest.raises(ModelError, match="no direct path"):
        Cantilever(paths={("x", "y"): plant.direct("x"), ("y", "y"): plant.direct("y")}, axes=("x", "y"))
    with pytest.raises(ModelError, match="path from"):
        Cantilever(paths={("x", "x"): plant.direct("x"), ("q", "x"): plant.direct("x")})
    two = Controller(TS, {ax: axis_controller(plant, ax) for ax in ("x", "y")})
    with pytest.raises(ModelError, match="no axis z"):
        simulate_closed_loop(two, plant, {"x": np.zeros(10)})
    small = Cantilever(paths={("x", "x"): plant.direct("x")}, sample_time_s=TS)
    with pytest.raises(ModelError, match="axis y, which the plant does not have"):
        simulate_closed_loop(two, small, {"x": np.zeros(10)})
    with pytest.raises(InputError, match="shape"):
        simulate_closed_loop(ctrl, plant, np.zeros((10, 2)))
    with pytest.raises(InputError, match="unknown axes"):
        simulate_closed_loop(ctrl, plant, {"w": np.zeros(10)})


def test_start_up_at_rest_with_a_delayed_hysteresis_path():
    """A reference already at 5 µm at k = 0 moves the output exactly like the same step after rest (issue 22):
    a path with a hysteresis delay sees the rest voltage before k = 0, not U_0 (which moved it a sample early,
    by up to 9 % of the step)."""
    from dataclasses import replace

    base = paper_cantilever()
    paths = dict(base.paths)
    paths[("y", "y")] = replace(paths[("y", "y")], hysteresis=replace(paths[("y", "y")].hysteresis, delay_samples=2))
    paths[("y", "z")] = replace(paths[("y", "z")], hysteresis=replace(paths[("y", "z")].hysteresis, delay_samples=3))
    plant = Cantilever(paths=paths, sample_time_s=TS, quantum_um=0.0)
    ctrl = Controller(TS, {ax: axis_controller(plant, ax) for ax in plant.axes})
    n, k0 = 600, 250
    now = simulate_closed_loop(ctrl, plant, {"y": np.full(n, 5.0)})
    later = simulate_closed_loop(ctrl, plant, {"y": np.where(np.arange(n) >= k0, 5.0, 0.0)})
    assert np.all(later.y_true["y"][:k0] == 0.0)
    for ax in plant.axes:
        np.testing.assert_allclose(now.y_true[ax][: n - k0], later.y_true[ax][k0:], rtol=0, atol=1e-9)
    assert np.all(now.y_true["y"][:3] == 0.0) and now.y_true["y"][3] != 0.0   # 2 samples of delay + the sensor's 1
