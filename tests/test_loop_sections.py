"""Contract version 3, filters as second-order sections: the data model, the loop, replay, C and MATLAB.

The creep case of issue 23: a creep inverse with time constants from 0.1 s to 100 s at 0.2 ms, as one
polynomial, has a static gain of -2 and a pole outside the unit circle from rounding alone; as sections
(one per real pole, built from its poles and zeros) its static gain is 1 to 1e-12.  Loop comparisons:
1e-9 µm / V (the same operations up to rounding).
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from piezo_ident.control.controller import AxisController, Controller, CrossTerm
from piezo_ident.control.discrete import DiscreteTF, for_target, needs_sections, series
from piezo_ident.errors import ModelError
from piezo_ident.export import export_controller
from piezo_ident.export.harness import CHarness, find_cc
from piezo_ident.simulate.loop import simulate_closed_loop

sys.path.insert(0, str(Path(__file__).parent))
from _axes_devices import TS, full_cross_controller, stage3, steps  # noqa: E402
from _loop_reference import reference_replay  # noqa: E402

CC = find_cc()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler on the PATH")


def creep_inverse() -> tuple[DiscreteTF, DiscreteTF]:
    """Seven first-order creep terms, tau 0.1 .. 100 s, inverted: (sections, the same as one polynomial)."""
    taus = np.geomspace(0.1, 100.0, 7)
    poles = np.exp(-TS / taus)
    zeros = np.exp(-TS / (1.3 * taus))
    gain = float(np.prod(1 - poles) / np.prod(1 - zeros))
    return DiscreteTF.from_zpk(zeros, poles, gain), DiscreteTF.normalised(np.poly(zeros) * gain, np.poly(poles))


def test_creep_inverse_keeps_its_static_gain_in_sections():
    sections, poly = creep_inverse()
    assert abs(sections.dc_gain() - 1.0) < 1e-12 and sections.is_stable() and sections.order == 7 * 2
    # the polynomial is broken by rounding alone (the numbers: sum(a) ~ 1e-15, gain far from 1, |z| > 1)
    assert abs(poly.dc_gain() - 1.0) > 0.5 and not poly.is_stable()
    # the kernel runs the sections as scipy's sosfilt does (Q = the creep inverse, Ĝ = 0: v is Q applied to r);
    # the polynomial run the same way diverges
    from scipy.signal import lfilter, sosfilt

    base = full_cross_controller(stage3()).axes["x"]
    zero = DiscreteTF([0.0], [1.0])
    n = 20000
    r = np.where(np.arange(n) > 10, 1.0, 0.0)
    ctrl = Controller(TS, {"x": AxisController(base.compensator, (-1e3, 1e3), sections, zero)})
    v = ctrl.replay({"x": r}, {"x": np.zeros(n)})["v"]["x"]
    assert np.all(np.isfinite(v)) and 1.0 < v[-1] < v[20]         # falls from 1.3^7 towards its gain 1
    np.testing.assert_allclose(v, sosfilt(np.array(sections.sos), r), rtol=0, atol=1e-9)
    with np.errstate(all="ignore"):
        assert np.max(np.abs(lfilter(poly.b, poly.a, r))) > 1e6         # the polynomial diverges
    with pytest.raises(ModelError, match="unstable"):                    # and a controller refuses it
        AxisController(base.compensator, (-1e3, 1e3), poly, zero)


def sectioned(ctrl: Controller) -> Controller:
    """Every filter of a controller in sections (factored from its polynomial: well conditioned here)."""
    def sec(tf):
        return for_target(tf, near_one=2.0)              # every pole is "near 1": always sections

    axes = {}
    for name, a in ctrl.axes.items():
        axes[name] = AxisController(a.compensator, a.voltage_limits_v, sec(a.imc_controller), sec(a.internal_model),
                                    cross={o: CrossTerm(sec(t.imc_controller), sec(t.internal_model))
                                           for o, t in a.cross.items()}, forward=a.forward)
    return Controller(ctrl.sample_time_s, axes)


def test_sections_run_like_the_polynomials_in_the_loop_replay_and_the_contract_text():
    plant = stage3()
    poly = full_cross_controller(plant)
    sec = sectioned(poly)
    assert sec.version == 3 and all(a.internal_model.is_sections and a.internal_model.is_strictly_causal
                                    for a in sec.axes.values())
    rng = np.random.default_rng(9)
    r = steps(plant.axes, 1500, rng)
    r["y"][900:] = 40.0                                            # clipping active too
    noise = rng.standard_normal((1500, 3)) * 0.02
    a = simulate_closed_loop(poly, plant, r, noise_um=noise)
    b = simulate_closed_loop(sec, plant, r, noise_um=noise)
    for ax in plant.axes:
        np.testing.assert_allclose(b.u[ax], a.u[ax], rtol=0, atol=1e-9)
    rep = sec.replay(b.r, b.m)
    doc = json.loads(json.dumps(sec.to_dict(), default=float))
    assert "sos" in doc["axes"]["x"]["internal_model"] and "sos" in doc["axes"]["x"]["cross"]["y"]["imc_controller"]
    text = reference_replay(doc, b.r, b.m)
    for name in ("v", "u", "yhat", "e"):
        for ax in plant.axes:
            np.testing.assert_array_equal(rep[name][ax], getattr(b, name)[ax])
            np.testing.assert_allclose(text[name][ax], rep[name][ax], rtol=0, atol=1e-9, err_msg=f"{name} {ax}")


@needs_cc
def test_c_runs_the_sections_of_the_file(tmp_path):
    plant = stage3()
    sec = sectioned(full_cross_controller(plant))
    rng = np.random.default_rng(2)
    r = steps(plant.axes, 1200, rng)
    r["z"][700:] = -40.0
    res = simulate_closed_loop(sec, plant, r, rng=rng)
    export_controller(sec, "c", tmp_path / "d")
    source = (tmp_path / "d" / "piezo_controller.c").read_text()
    assert "x_sos_g" in source and "x_b_g" not in source
    u = CHarness.build(tmp_path / "d", cc=CC, extra_flags=("-Wshadow",)).replay(res.r, res.m)
    for ax in plant.axes:
        np.testing.assert_allclose(u[ax], res.u[ax], rtol=0, atol=1e-9, err_msg=ax)
    export_controller(sec, "c", tmp_path / "f", float_type="float")
    CHarness.build(tmp_path / "f", cc=CC, extra_flags=("-Wdouble-promotion", "-Wconversion", "-Wshadow"))


def test_sections_in_the_file_are_version_3_and_checked(tmp_path):
    plant = stage3()
    sec = sectioned(full_cross_controller(plant))
    doc = sec.to_dict()
    assert doc["version"] == 3
    back = Controller.from_dict(json.loads(json.dumps(doc, default=float)))
    np.testing.assert_array_equal(back.axes["z"].cross["x"].imc_controller.sos, sec.axes["z"].cross["x"].imc_controller.sos)
    with pytest.raises(ModelError, match="version 3"):
        Controller.from_dict(dict(doc, version=2))
    bad = json.loads(json.dumps(doc, default=float))
    for row in bad["axes"]["x"]["internal_model"]["sos"]:
        row[0] = 0.5                                               # no section with b0 = 0: not strictly causal
    with pytest.raises(ModelError):
        Controller.from_dict(bad)
    with pytest.raises(ModelError, match="a0 = 1"):
        DiscreteTF.from_sos([[1.0, 0.0, 0.0, 2.0, 0.0, 0.0]])
    text = export_controller(sec, "matlab", tmp_path / "s.m").files[0].read_text()
    assert "piezo_x.internal_model.sos = [" in text and "piezo_x.cross.y.imc_controller.sos = [" in text


def test_for_target_and_series_keep_the_filter():
    w = np.geomspace(1.0, np.pi / TS, 50)
    g = DiscreteTF([0.0, 0.0, 0.02, 0.01, 0.004], [1.0, -2.2, 1.6, -0.39, 0.01])
    t = for_target(g)
    assert t.is_sections and t.is_strictly_causal
    np.testing.assert_allclose(t.freqresp(w, TS), g.freqresp(w, TS), rtol=1e-9)
    low = DiscreteTF([0.1], [1.0, -0.9])
    assert for_target(low) is low
    both = series(low, t)
    assert both.is_sections
    np.testing.assert_allclose(both.freqresp(w, TS), low.freqresp(w, TS) * g.freqresp(w, TS), rtol=1e-9)
    assert replace(low).to_dict() == {"b": [0.1], "a": [1.0, -0.9]}
