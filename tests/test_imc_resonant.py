"""IMC for resonant plants (issue 12): modes and their uncertainty, the robust check, the per-mode decision,
and the chain on made-up stages whose model is a few % off in the mode frequencies."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from _resonant_stages import (TS, mode, mode_and_slow_pole, model_of, stage, synth, two_mode_stage, validate)
from piezo_ident.control.discrete import series
from piezo_ident.control.imc import design_imc, internal_model_tf
from piezo_ident.control.imc.modes import MIN_FREQUENCY_ERROR, find_modes, perturbed_plants, with_modes
from piezo_ident.control.imc.robust import MAX_OVERSHOOT, ROBUST_TOLERANCE, TruePlant, loop_step_response
from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.io.files import write_json_atomic
from piezo_ident.models.dynamics import Dynamics, paper_dynamics


# ------------------------------------------------------------------------------------------- the check's loop
@pytest.mark.parametrize("dyn, ts, delay, gain", [(paper_dynamics()["y"], 2e-4, 0, 1.0),
                                                  (two_mode_stage(), TS, 3, 1.7)])
def test_the_loop_against_its_own_model_is_the_nominal_response(dyn, ts, delay, gain):
    des = design_imc(dyn, 0.01, ts, delay_samples=delay, static_gain=gain)
    y = loop_step_response(des.imc_controller, des.internal_model, TruePlant.build("n", dyn, gain, delay, ts),
                           des.nominal.response.size)
    np.testing.assert_allclose(y, des.nominal.response, atol=1e-8)
    assert np.all(y[:1 + delay] == 0.0)      # the sensor's sample and the delay


def test_the_loop_against_another_plant_is_the_imc_closed_loop():
    # T_true = Q G / (1 + Q (G - Ĝ)), evaluated at one frequency from the step response's DFT of its increments
    model, truth = mode_and_slow_pole(309.0), mode_and_slow_pole(300.0)
    des = design_imc(model, 0.02, TS, design="cancel")
    n = 2 ** 14
    y = loop_step_response(des.imc_controller, des.internal_model, TruePlant.build("t", truth, 1.0, 0, TS), n)
    h = np.diff(np.concatenate([[0.0], y]))            # impulse response
    q, gh, g = des.imc_controller, des.internal_model, internal_model_tf(truth, TS)
    w = np.array([2 * math.pi * 100.0, 2 * math.pi * 300.0])
    t_true = q.freqresp(w, TS) * g.freqresp(w, TS) / (1 + q.freqresp(w, TS) * (g.freqresp(w, TS)
                                                                                - gh.freqresp(w, TS)))
    dft = np.array([np.sum(h * np.exp(-1j * wi * TS * np.arange(n))) for wi in w])
    np.testing.assert_allclose(dft, t_true, rtol=1e-6)


# ------------------------------------------------------------------------------------------- modes
def test_modes_are_the_complex_pairs_slowest_first():
    d = two_mode_stage()
    ms = find_modes(d)
    assert [round(m.frequency_hz) for m in ms] == [400, 2500]
    assert [m.damping for m in ms] == pytest.approx([0.03, 0.02])
    # no uncertainty stated: the floors
    assert all(m.frequency_std is None and m.frequency_error == MIN_FREQUENCY_ERROR for m in ms)
    assert find_modes(paper_dynamics()["y"]) == []


@settings(max_examples=20, deadline=None)
@given(f_hz=st.floats(100.0, 3000.0), zeta=st.floats(0.01, 0.2), rel=st.floats(0.002, 0.05))
def test_mode_uncertainty_is_the_fits_carried_to_frequency_and_damping(f_hz, zeta, rel):
    # the 1-sigma of (Re p, Im p) carried to (omega, zeta) to first order: checked against samples of p
    p = mode(f_hz, zeta)[0]
    s_re, s_im = rel * abs(p.real) + 1e-9, 0.5 * rel * p.imag
    d = Dynamics([], [p, p.conjugate()], extra={"uncertainty": {"poles_std": [[s_re, s_im], [s_re, s_im]]}})
    m = find_modes(d)[0]
    rng = np.random.default_rng(0)
    samples = p + rng.normal(0, s_re, 20000) + 1j * rng.normal(0, s_im, 20000)
    assert m.frequency_std == pytest.approx(np.std(np.abs(samples)), rel=0.05)
    assert m.damping_std == pytest.approx(np.std(-samples.real / np.abs(samples)), rel=0.05)
    assert m.frequency_error == pytest.approx(max(2 * m.frequency_std / m.frequency_rad_s, MIN_FREQUENCY_ERROR))


def test_the_joint_covariance_is_read_before_the_per_root_stds():
    p = mode(300.0, 0.04)[0]
    cov = {"parameters": [["pole", 0, "re"], ["pole", 0, "im"], ["pole", 1, "re"], ["pole", 1, "im"]],
           "matrix": (np.diag([1.0, 400.0, 1.0, 400.0])).tolist()}
    d = Dynamics([], [p, p.conjugate()], extra={"uncertainty": {"covariance": cov,
                                                                 "poles_std": [[50.0, 50.0], [50.0, 50.0]]}})
    m = find_modes(d)[0]
    # sigma_im = 20 rad/s dominates: sigma_omega = (Im p / |p|) 20
    assert m.frequency_std == pytest.approx(20.0 * p.imag / abs(p), rel=1e-3)


def test_perturbed_plants_move_one_mode_over_its_error_and_keep_d0():
    d = two_mode_stage()
    ms = find_modes(d)
    plants = perturbed_plants(d, ms)
    assert plants[0].label == "nominal" and len(plants) == 1 + 6 * 2 + 2
    for pl in plants[1:]:
        assert abs(pl.dynamics(0.0) - 1.0) < 1e-12
        moved = find_modes(pl.dynamics)
        for k, (m0, m1) in enumerate(zip(ms, moved)):
            ratio = m1.frequency_rad_s / m0.frequency_rad_s - 1.0
            if k in pl.modes:
                assert abs(ratio) in (pytest.approx(m0.frequency_error), pytest.approx(m0.frequency_error / 2))
            else:
                assert ratio == pytest.approx(0.0, abs=1e-12)
        assert pl.dynamics.poles[-1] == d.poles[-1]      # the real pole stays
    assert with_modes(d, {}).poles.tolist() == d.poles.tolist()


# ------------------------------------------------------------------------------------------- the decision
def test_plants_without_modes_get_exactly_the_cancel_design():
    for ax, d in paper_dynamics().items():
        full, cancel = design_imc(d, 0.02, 2e-4), design_imc(d, 0.02, 2e-4, design="cancel")
        assert full.resonance is None and cancel.resonance is None
        assert full.tau_s == cancel.tau_s
        assert np.array_equal(full.imc_controller.b, cancel.imc_controller.b)
        assert np.array_equal(full.imc_controller.a, cancel.imc_controller.a)
        assert "resonance" not in full.to_dict()


def test_a_robust_cancellation_is_the_cancel_design_with_its_check():
    d = mode_and_slow_pole()
    full, cancel = design_imc(d, 0.02, TS), design_imc(d, 0.02, TS, design="cancel")
    assert np.array_equal(full.imc_controller.b, cancel.imc_controller.b)
    r = full.resonance
    assert r.robust and [m.treatment for m in r.modes] == ["cancel"]
    assert r.check.worst_settling_time_s <= (1 + ROBUST_TOLERANCE) * 0.02
    assert len(r.check.cases) == 7 and "cancelled" in r.modes[0].why


def test_a_fragile_cancellation_is_replaced_and_the_nominal_loop_is_exact():
    # two modes at 2.5 ms: cancelling both, the loop with the modes 3 % off settles 10-15 % late; the full design
    # keeps the 2.5 kHz mode in Ĝ₊ (F of order 5 is slow there)
    d = two_mode_stage()
    cancel = design_imc(d, 0.0025, TS, design="cancel")
    assert not cancel.robust and not cancel.meets_spec and cancel.nominal.meets_spec
    assert "the full design decides per mode" in cancel.reason
    full = design_imc(d, 0.0025, TS)
    r = full.resonance
    assert r.robust and full.meets_spec
    assert [m.treatment for m in r.modes][1] == "keep" and r.modes[0].treatment != "keep"
    assert r.check.worst_settling_time_s <= (1 + ROBUST_TOLERANCE) * 0.0025
    assert r.check.worst_overshoot <= MAX_OVERSHOOT
    assert full.nominal.settling_time_s <= 0.0025
    # Ĝ₊ Ĝ₋ = Ĝ and the nominal loop is F Ĝ₊, at the samples
    w = np.geomspace(10.0, 0.9 * math.pi / TS, 50)
    g = full.internal_model.freqresp(w, TS)
    np.testing.assert_allclose(full.noninvertible.freqresp(w, TS) * full.invertible.freqresp(w, TS), g, rtol=1e-7)
    f_plus = series(full.filter, full.noninvertible).filter(np.ones(full.nominal.response.size))
    np.testing.assert_allclose(full.nominal.response, f_plus, atol=1e-9)
    kept_hz = np.abs(full.kept_poles) / (2 * math.pi)
    assert np.sum(np.abs(kept_hz - 2500.0) < 1e-6) == 2 and full.kept_poles.size == 2 * sum(
        m.treatment != "cancel" for m in r.modes)
    # the continuous counterparts: D₊ D₋ = D
    cf = full.continuous_forms()
    s = 1j * w
    dp = np.polyval(cf["D_plus"]["num"], s) / np.polyval(cf["D_plus"]["den"], s)
    dm = np.polyval(cf["D_minus"]["num"], s) / np.polyval(cf["D_minus"]["den"], s)
    np.testing.assert_allclose(dp * dm, d(s), rtol=1e-9)


def test_a_notch_sits_on_the_unit_circle_at_the_modes_damped_frequency():
    d = mode_and_slow_pole(300.0, 0.01)
    des = design_imc(d, 0.003, TS)
    r = des.resonance
    assert r.robust and r.modes[0].treatment in ("notch", "wide notch")
    zeros = des.filter.zeros()
    on_circle = zeros[np.abs(np.abs(zeros) - 1.0) < 1e-9]
    assert on_circle.size >= 2
    wd = d.poles[0].imag
    lo, hi = wd * (1 - r.modes[0].mode.frequency_error), wd * (1 + r.modes[0].mode.frequency_error)
    assert np.all((np.abs(np.angle(on_circle)) / TS >= lo) & (np.abs(np.angle(on_circle)) / TS <= hi))
    assert des.notches_rad_s.size == on_circle.size // 2


def test_a_spec_no_design_meets_robustly_is_said_with_what_would():
    d = two_mode_stage()
    des = design_imc(d, 0.0015, TS)
    r = des.resonance
    assert des.nominal.meets_spec and not r.robust and not des.meets_spec
    assert "no design meets the 1.5 ms spec robustly" in des.reason
    assert r.suggested_settling_time_s is not None and r.suggested_settling_time_s > 0.0015
    assert f"reaches {r.suggested_settling_time_s * 1e3:.3g} ms" in des.reason
    # ... and it does
    assert design_imc(d, r.suggested_settling_time_s, TS).resonance.robust
    rec = json.loads(json.dumps(des.to_dict(), allow_nan=False, default=lambda x: x.tolist()))
    assert rec["resonance"]["robust"] is False and len(rec["resonance"]["candidates"]) > 1


def test_the_fits_uncertainty_widens_the_check():
    # a mode known to 5 % (1 sigma) is checked at 10 %: at 6 ms cancelling it is no longer robust (6.4 ms)
    p = mode(300.0, 0.04)[0]
    base = mode_and_slow_pole()
    std = [[0.0, 0.05 * p.imag], [0.0, 0.05 * p.imag], [0.0, 0.0]]
    vague = Dynamics(base.zeros, base.poles, extra={"uncertainty": {"poles_std": std}})
    m = find_modes(vague)[0]
    assert m.frequency_error == pytest.approx(2 * m.frequency_std / m.frequency_rad_s) and m.frequency_error > 0.09
    assert design_imc(base, 0.006, TS, design="cancel").robust
    assert not design_imc(vague, 0.006, TS, design="cancel").robust
    assert design_imc(vague, 0.006, TS).robust            # the full design finds one that is


# ------------------------------------------------------------------------------------------- the chain, true device
def _chain(truth_dyn, model_dyn, spec, design="full", delay=0):
    truth = stage(truth_dyn, delay)
    res = synth(model_of(truth, model_dyn), spec, design)
    return res, validate(res.controller, truth, spec)


def _assert_meets(res, val, spec):
    assert res.meets_spec and val.passed, val.reasons
    for ax, a in val.axes.items():
        assert a.worst_settling_time_s <= 1.10 * spec + 0.5 * TS
        assert a.overshoot_pct <= 100 * MAX_OVERSHOOT
        assert np.isfinite(a.disturbance_settling_time_s)


@pytest.mark.slow
@pytest.mark.parametrize("spec", [0.02, 0.005])
def test_stage_with_a_mode_and_a_slow_pole_model_3_percent_off_meets_20_and_5_ms(spec):
    truth = mode_and_slow_pole(300.0, 0.04)
    res, val = _chain({"y": truth, "z": truth}, {"y": mode_and_slow_pole(309.0), "z": mode_and_slow_pole(291.0)},
                      spec)
    _assert_meets(res, val, spec)
    for d in res.designs.values():
        assert d.voltage.within_limits or d.voltage.max_step_um > 1.0   # the 1 µm steps are within the limits


@pytest.mark.slow
def test_two_mode_stage_at_a_fast_spec_where_cancelling_both_rings():
    truth = two_mode_stage()
    model = {"y": two_mode_stage(412.0, 2575.0), "z": two_mode_stage(388.0, 2425.0)}
    res, val = _chain({"y": truth, "z": truth}, model, 0.0025)
    _assert_meets(res, val, 0.0025)
    assert all(d.resonance.modes[1].treatment == "keep" for d in res.designs.values())
    cancel, val_cancel = _chain({"y": truth, "z": truth}, model, 0.0025, design="cancel")
    assert not cancel.meets_spec and not val_cancel.passed       # the old full design: 2.9 ms on z


@pytest.mark.slow
def test_a_stage_with_an_input_delay_of_whole_samples():
    truth = mode_and_slow_pole()
    res, val = _chain({"y": truth, "z": truth}, {"y": mode_and_slow_pole(309.0), "z": mode_and_slow_pole(291.0)},
                      0.005, delay=2)
    assert all(d.delay_samples == 2 for d in res.designs.values())
    _assert_meets(res, val, 0.005)


# ------------------------------------------------------------------------------------------- synthesis and CLI
@pytest.fixture(scope="module")
def two_mode_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("resonant")
    truth = two_mode_stage()
    s = stage({"y": truth, "z": truth})
    write_json_atomic(d / "model.json", model_of(s, {"y": two_mode_stage(412.0, 2575.0),
                                                     "z": two_mode_stage(388.0, 2425.0)}))
    return d


def run(*args):
    from piezo_ident.cli.main import main

    return CliRunner().invoke(main, [str(a) for a in args])


def test_synthesis_warns_when_the_spec_is_not_met_robustly(two_mode_files):
    from piezo_ident.control.imc import synthesize_controller
    from piezo_ident.io.modelfile import load_model

    with pytest.warns(PiezoIdentWarning, match="no design meets the 1.5 ms spec robustly"):
        res = synthesize_controller(load_model(two_mode_files / "model.json"), 0.0015, axes=("y",))
    assert not res.meets_spec
    assert res.controller.extra["design"]["meets_spec"] is False


def test_cli_reports_each_mode_and_exits_0_when_robust(two_mode_files, tmp_path):
    out = tmp_path / "c.json"
    # the 2.5 ms filters themselves (at the limits synth-imc would design them for 4 ms: y's 2.5 ms filter
    # overshoots 6 % on the saturating full-range step)
    res = run("synth-imc", two_mode_files / "model.json", "--settling-time", "0.0025", "-o", out, "--spec-filters")
    assert res.exit_code == 0, res.output
    assert "412 Hz, zeta 0.03" in res.output and "2575 Hz, zeta 0.02" in res.output
    assert ": keep;" in res.output and "robust: worst perturbed loop settles in" in res.output
    rec = json.loads(out.read_text())["axes"]["y"]["resonance"]
    assert rec["robust"] is True and [m["treatment"] for m in rec["modes"]][1] == "keep"
    js = run("synth-imc", two_mode_files / "model.json", "--settling-time", "0.0025", "-o", out, "--json",
             "--spec-filters")
    summ = json.loads(js.stdout)["axes"]["z"]["resonance"]
    assert summ["robust"] is True and summ["worst_overshoot"] <= MAX_OVERSHOOT


def test_cli_exits_1_with_the_reason_when_no_design_is_robust(two_mode_files, tmp_path):
    out = tmp_path / "c.json"
    res = run("synth-imc", two_mode_files / "model.json", "--settling-time", "0.0015", "-o", out, "--spec-filters")
    assert res.exit_code == 1, res.output
    assert "NOT ROBUST: no design meets the 1.5 ms spec robustly" in res.output
    assert "a robust design reaches" in res.output and "Traceback" not in res.output
    assert out.exists()                                    # written, like a missed nominal spec
    res = run("synth-imc", two_mode_files / "model.json", "--settling-time", "0.0025", "-o", out,
              "--design", "cancel", "--spec-filters")
    assert res.exit_code == 1 and "NOT ROBUST" in res.output
