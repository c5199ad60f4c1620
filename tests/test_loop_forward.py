"""Contract version 3, the limits in the loop (`forward`): no windup, in the Python loop, replay, C and MATLAB.

References: tests/_loop_reference.py's reference_replay (the contract's text on the JSON lists, version 3
included) and the unclipped version-2 loop (w_k = v_k to rounding: the forward model inverts the
compensator exactly).  Tolerances: 1e-9 µm / V where the operations are the same up to rounding.
"""

from __future__ import annotations

import json
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from piezo_ident.control.controller import Controller, limits_in_loop
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.export import export_controller
from piezo_ident.export.harness import CHarness, find_cc
from piezo_ident.simulate.loop import simulate_closed_loop
from piezo_ident.simulate.metrics import StepEvent, step_metrics
from piezo_ident.simulate.plant import paper_cantilever

sys.path.insert(0, str(Path(__file__).parent))
from _axes_devices import TS, full_cross_controller, stage3, steps  # noqa: E402
from _loop_reference import reference_replay  # noqa: E402

CC = find_cc()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler on the PATH")


@pytest.fixture(scope="module")
def fast():
    """The project's 2x2 IMC of the paper's device at a 5 ms spec (version 2), and the same with `forward`."""
    from piezo_ident.control.imc import synthesize_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)   # about full-range steps saturating: the subject here
        c2 = synthesize_controller(paper_cantilever(TS).to_model(), 0.005).controller
    return c2, limits_in_loop(c2)


def step_run(ctrl, axis: str, size_um: float, n: int = 2000, start: int = 100):
    r = {ax: np.zeros(n) for ax in ("y", "z")}
    r[axis][start:] = size_um
    res = simulate_closed_loop(ctrl, paper_cantilever(TS), r)
    return res, step_metrics(res, StepEvent(axis, "reference", start, n, size_um))


def test_unclipped_version_3_is_version_2(fast):
    c2, c3 = fast
    assert c2.version == 2 and c3.version == 3 and all(a.forward is not None for a in c3.axes.values())
    for axis, size in (("y", 2.0), ("z", -1.5)):          # small steps: the voltage never reaches a limit
        a, _ = step_run(c2, axis, size)
        b, _ = step_run(c3, axis, size)
        for ax in ("y", "z"):
            assert np.max(np.abs(a.u[ax])) < 9.0
            np.testing.assert_allclose(b.w[ax], b.v[ax], rtol=0, atol=1e-9)
            for name in ("u", "v", "y_true"):
                np.testing.assert_allclose(getattr(b, name)[ax], getattr(a, name)[ax], rtol=0, atol=1e-9)


def test_clipped_version_3_does_not_wind_up(fast, record_property):
    """The paper's device at 5 ms, the paper's 23 µm step on y: version 2 winds up, version 3 does not.

    Measured (this project's loop): y overshoots 14.7 % and settles (5 %) in 23.4 ms with version 2,
    0.0 % and 15.2 ms with version 3; z's 11 µm step 1.0 % / 5.2 ms and 0.0 % / 8.2 ms."""
    c2, c3 = fast
    (r2, m2), (r3, m3) = step_run(c2, "y", 23.0), step_run(c3, "y", 23.0)
    assert np.sum(r2.u["y"] == 10.0) > 10 and np.sum(r3.u["y"] == 10.0) > 10   # the limit is active in both
    for name, m in (("v2", m2), ("v3", m3)):
        record_property(f"{name}_y_overshoot_pct", m.overshoot_pct)
        record_property(f"{name}_y_settling_ms", 1e3 * m.settling_time_s)
    assert m2.overshoot_pct > 5.0                                # windup, as issue 22 reports
    assert m3.overshoot_pct < 1.0 and m3.settling_time_s < m2.settling_time_s - 0.005
    assert abs(m3.static_error_um) < 0.01                        # and no static error (the memory is the device's)
    # the compensator's memory follows the voltage the stage got: the internal model's input is the forward model
    clipped = r3.u["y"] == 10.0
    assert np.max(np.abs(r3.w["y"][clipped] - r3.v["y"][clipped])) > 1.0


def three_axes_with_forward():
    plant = stage3()
    return plant, limits_in_loop(full_cross_controller(plant))


def test_replay_is_the_contract_text_with_clipping_active():
    plant, ctrl = three_axes_with_forward()
    rng = np.random.default_rng(3)
    r = steps(plant.axes, 1500, rng)
    r["x"][600:] = 45.0
    r["z"][1000:] = -30.0
    res = simulate_closed_loop(ctrl, plant, r, rng=rng)
    assert np.any(res.u["x"] == 10.0) and np.any(res.u["z"] == -10.0)
    rep = ctrl.replay(res.r, res.m)
    doc = json.loads(json.dumps(ctrl.to_dict(), default=float))
    assert doc["version"] == 3 and "forward" in doc["axes"]["x"]
    text = reference_replay(doc, res.r, res.m)
    for name in ("v", "w", "u", "yhat", "e"):
        for ax in plant.axes:
            np.testing.assert_array_equal(rep[name][ax], getattr(res, name)[ax])
            np.testing.assert_allclose(text[name][ax], rep[name][ax], rtol=0, atol=1e-9, err_msg=f"{name} {ax}")


@needs_cc
def test_c_equals_the_python_loop_with_clipping_active(fast, tmp_path):
    plant, ctrl = three_axes_with_forward()
    rng = np.random.default_rng(5)
    r = steps(plant.axes, 1500, rng)
    r["y"][500:] = 50.0
    res = simulate_closed_loop(ctrl, plant, r, rng=rng)
    assert np.sum(res.u["y"] == 10.0) > 10
    _, c3 = fast
    paper, _ = step_run(c3, "y", 23.0)
    for name, (c, run) in {"three": (ctrl, res), "paper": (c3, paper)}.items():
        export_controller(c, "c", tmp_path / name)
        u = CHarness.build(tmp_path / name, cc=CC, extra_flags=("-Wshadow",)).replay(run.r, run.m)
        for ax in run.axes:
            np.testing.assert_allclose(u[ax], run.u[ax], rtol=0, atol=1e-9, err_msg=f"{name} {ax}")
    export_controller(ctrl, "c", tmp_path / "f", float_type="float")
    CHarness.build(tmp_path / "f", cc=CC, extra_flags=("-Wdouble-promotion", "-Wconversion", "-Wshadow"))


def test_version_3_file_round_trips_and_is_checked(tmp_path):
    from piezo_ident.control.controller import load_controller, save_controller

    plant, ctrl = three_axes_with_forward()
    save_controller(ctrl, tmp_path / "c.json")
    back = load_controller(tmp_path / "c.json")
    assert back.version == 3
    np.testing.assert_array_equal(back.axes["y"].forward.weights, ctrl.axes["y"].forward.weights)
    doc = ctrl.to_dict()
    with pytest.raises(ModelError, match="version 3"):
        Controller.from_dict(dict(doc, version=2))
    without = Controller(TS, {ax: replace(a, forward=None) for ax, a in ctrl.axes.items()})
    assert without.version == 2
    text = export_controller(ctrl, "matlab", tmp_path / "c.m").files[0].read_text()
    assert "piezo_x.forward.radii = [" in text and "Version 3" in text
