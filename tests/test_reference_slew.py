"""Contract version 3, ``reference_slew``: the reference the loop follows moves at most rho T per sample.

References: tests/_loop_reference.py's reference_replay (the contract's text on the JSON lists) and the C export
(held to 1e-9 µm / V: the same operations up to rounding); the loop without the field is compared bit for bit
with the same controller behind a rate no step can reach (r' = r exactly then).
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
from piezo_ident.errors import ModelError
from piezo_ident.export import export_controller
from piezo_ident.export.harness import CHarness, find_cc
from piezo_ident.simulate.limits_choice import with_slew
from piezo_ident.simulate.loop import simulate_closed_loop

sys.path.insert(0, str(Path(__file__).parent))
from _axes_devices import TS, full_cross_controller, stage3, steps  # noqa: E402
from _loop_reference import reference_replay  # noqa: E402

CC = find_cc()


@pytest.fixture(scope="module")
def stage():
    plant = stage3()
    ctrl = limits_in_loop(full_cross_controller(plant))
    rng = np.random.default_rng(7)
    r = steps(plant.axes, 1500, rng)
    r["x"][600:] = 45.0                     # beyond the limits: the ramp reaches them and U is clipped
    r["z"][1000:] = -30.0
    slewed = with_slew(ctrl, {"x": 20e3, "z": 15e3})     # µm/s: 4 and 3 µm per sample
    return plant, ctrl, slewed, r


def _assert_c_replays(ctrl, folder: Path, res, axes) -> None:
    """The exported C controller replays the simulated loop's voltages to 1e-9 (skips without a compiler)."""
    if CC is None:
        pytest.skip("no C compiler on the PATH")
    export_controller(ctrl, "c", folder)
    u = CHarness.build(folder, cc=CC, extra_flags=("-Wshadow",)).replay(res.r, res.m)
    for ax in axes:
        np.testing.assert_allclose(u[ax], res.u[ax], rtol=0, atol=1e-9, err_msg=ax)


def test_the_loop_is_the_contract_text_with_the_slew_and_clipping_active(stage, tmp_path):
    plant, _, ctrl, r = stage
    res = simulate_closed_loop(ctrl, plant, r, rng=np.random.default_rng(1))
    assert np.sum(res.u["x"] == 10.0) > 5 and np.any(res.u["z"] == -10.0)
    doc = json.loads(json.dumps(ctrl.to_dict(), default=float))
    assert doc["version"] == 3 and doc["axes"]["x"]["reference_slew"] == 20e3 and "reference_slew" not in doc["axes"]["y"]
    rep = ctrl.replay(res.r, res.m)
    text = reference_replay(doc, res.r, res.m)
    for name in ("v", "w", "u", "yhat", "e"):
        for ax in plant.axes:
            np.testing.assert_array_equal(rep[name][ax], getattr(res, name)[ax])
            np.testing.assert_allclose(text[name][ax], rep[name][ax], rtol=0, atol=1e-9, err_msg=f"{name} {ax}")
    # the slew acted: r' = e + (m - yhat) moves by at most 4 µm per sample where r jumps by over 20 µm
    jump = np.diff(res.e["x"] + (res.m["x"] - res.yhat["x"]))
    assert np.max(np.abs(jump)) <= 20e3 * TS + 1e-9 and np.max(np.abs(np.diff(r["x"]))) > 20.0
    _assert_c_replays(ctrl, tmp_path / "c", res, plant.axes)
    export_controller(ctrl, "c", tmp_path / "f", float_type="float")
    CHarness.build(tmp_path / "f", cc=CC, extra_flags=("-Wdouble-promotion", "-Wconversion", "-Wshadow"))
    text = export_controller(ctrl, "matlab", tmp_path / "c.m").files[0].read_text()
    assert "piezo_x.reference_slew = 20000.0;" in text and "piezo_y.reference_slew" not in text


def test_without_the_field_the_loop_is_unchanged_bit_for_bit(stage):
    """No field: r' = r.  A rate no step reaches gives r' = r exactly too (r_k itself within rho T), so the two
    runs are equal bit for bit, and the file written without the field keeps its version."""
    plant, ctrl, _, r = stage
    a = simulate_closed_loop(ctrl, plant, r, rng=np.random.default_rng(2))
    b = simulate_closed_loop(with_slew(ctrl, {ax: 1e12 for ax in plant.axes}), plant, r, rng=np.random.default_rng(2))
    for name in ("u", "v", "w", "e", "y_true"):
        for ax in plant.axes:
            np.testing.assert_array_equal(getattr(a, name)[ax], getattr(b, name)[ax])
    v2 = full_cross_controller(plant)
    assert v2.version == 2 and "reference_slew" not in json.dumps(v2.to_dict(), default=float)


def test_the_ramp_starts_where_the_stage_is():
    """r'_{-1} = m_0: a sensor reading -100 µm at rest with the reference there holds the loop at rest (no ramp
    from 0), and a step from there ramps at rho; feedforward only, r'_{-1} = 0."""
    plant = stage3()
    ctrl = with_slew(limits_in_loop(full_cross_controller(plant)), {"x": 5e3})
    n = 200
    r = {ax: np.full(n, -100.0 if ax == "x" else 0.0) for ax in plant.axes}
    m = {ax: a.copy() for ax, a in r.items()}
    rep = ctrl.replay(r, m)
    assert np.all(rep["e"]["x"] == 0.0) and np.max(np.abs(rep["v"]["x"])) < 1e-12
    r["x"][50:] = -90.0
    rep = ctrl.replay(r, m)
    followed = rep["e"]["x"] + (m["x"] - rep["yhat"]["x"])           # r'_k
    np.testing.assert_allclose(followed[50:60], -100.0 + np.arange(1, 11), rtol=0, atol=1e-9)  # 5 mm/s: 1 µm/sample
    np.testing.assert_allclose(followed[60:], -90.0, rtol=0, atol=1e-9)


def test_feedforward_only_follows_the_ramp_from_rest(stage, tmp_path):
    """Feedforward only (no sensor): e_k = r'_k from r'_{-1} = 0; the contract text and the C code agree."""
    from test_loop_feedforward import feedforward

    plant, ctrl, _, r = stage
    ff = with_slew(feedforward(ctrl), {"x": 20e3, "y": 5e3})
    res = simulate_closed_loop(ff, plant, r, rng=np.random.default_rng(3))
    assert np.any(res.u["x"] == 10.0)
    ramp = np.minimum(r["y"], 1.0 * np.arange(1, r["y"].size + 1))       # 5 mm/s: 1 µm per sample from 0
    assert r["y"][0] > 3.0 and np.all(res.e["y"][:3] == ramp[:3])
    doc = json.loads(json.dumps(ff.to_dict(), default=float))
    text = reference_replay(doc, res.r, res.m)
    for ax in plant.axes:
        np.testing.assert_allclose(text["u"][ax], res.u[ax], rtol=0, atol=1e-9)
        np.testing.assert_allclose(text["e"][ax], res.e[ax], rtol=0, atol=1e-9)
    _assert_c_replays(ff, tmp_path / "d", res, plant.axes)


def test_the_field_is_version_3_and_checked():
    plant = stage3()
    doc = with_slew(full_cross_controller(plant), {"y": 1e3}).to_dict()
    assert doc["version"] == 3
    Controller.from_dict(json.loads(json.dumps(doc, default=float)))
    with pytest.raises(ModelError, match="reference_slew"):
        Controller.from_dict(dict(doc, version=2))
    bad = json.loads(json.dumps(doc, default=float))
    bad["axes"]["y"]["reference_slew"] = -1.0
    with pytest.raises(ModelError):
        Controller.from_dict(bad)
    with pytest.raises(ModelError, match="reference_slew"):
        replace(full_cross_controller(plant).axes["y"], reference_slew_um_per_s=0.0)
