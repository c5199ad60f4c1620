"""IMC design (paper section IV-C): nominal prediction, exactness, robustness figure, errors."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.control.controller import Controller
from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.control.imc import (MIN_SETTLING_SAMPLES, design_imc, filter_order, format_apart, internal_model_tf,
                                     model_error, synthesize_controller)
from piezo_ident.control.settling import step_metrics
from piezo_ident.simulate.plant import paper_cantilever

TS = 2e-4


def paper_model() -> dict:
    return paper_cantilever().to_model()


def closed_loop(axis_ctrl, hysteresis: PIModel, dynamics: Dynamics, r: np.ndarray, sample_time_s: float,
                disturbance: np.ndarray | None = None):
    """The six lines of contract section 3 against one nonlinear axis (PI then D, ZOH), written out by hand.

    The plant: h_k = H(U_k); x_{k+1} = A x_k + B h_k; m_k = C x_k + D h_{k-1} (sensor read before U_k).
    """
    a, b, c, d = dynamics.state_space(sample_time_s)
    n = r.size
    x = np.zeros(a.shape[0])
    h_prev = 0.0
    hp = hysteresis.initial_state.copy()  # plant play operators
    cp = axis_ctrl.compensator.initial_state.copy()
    qb, qa = axis_ctrl.imc_controller.b, axis_ctrl.imc_controller.a
    gb, ga = axis_ctrl.internal_model.b, axis_ctrl.internal_model.a
    v, yh, e, u, m = (np.zeros(n) for _ in range(5))
    dist = np.zeros(n) if disturbance is None else disturbance
    lo, hi = axis_ctrl.voltage_limits_v
    for k in range(n):
        m[k] = c @ x + d * h_prev + dist[k]
        yh[k] = sum(gb[i] * v[k - i] for i in range(1, gb.size) if k - i >= 0) \
            - sum(ga[i] * yh[k - i] for i in range(1, ga.size) if k - i >= 0)
        e[k] = r[k] - (m[k] - yh[k])
        v[k] = sum(qb[i] * e[k - i] for i in range(qb.size) if k - i >= 0) \
            - sum(qa[i] * v[k - i] for i in range(1, qa.size) if k - i >= 0)
        comp = axis_ctrl.compensator
        cp = np.maximum(v[k] - comp.radii, np.minimum(v[k] + comp.radii, cp))
        u[k] = min(hi, max(lo, comp.offset + comp.weights @ cp))
        hp = np.maximum(u[k] - hysteresis.radii, np.minimum(u[k] + hysteresis.radii, hp))
        h = hysteresis.offset + hysteresis.weights @ hp
        x = a @ x + b * h
        h_prev = h
    return {"m": m, "v": v, "u": u, "e": e, "yhat": yh}


# --------------------------------------------------------------------------- the paper's models
@pytest.fixture(scope="module")
def paper_full():
    d = paper_dynamics()
    return {ax: design_imc(d[ax], 0.02, TS, design="full", axis=ax) for ax in ("y", "z")}


@pytest.mark.parametrize("axis", ["y", "z"])
def test_full_design_meets_20ms_on_the_paper_models(paper_full, axis):
    des = paper_full[axis]
    n = des.nominal
    assert n.meets_spec
    # the spec is met to within one sample period (the 10 % acceptance margin is 2 ms)
    assert 0.02 - TS <= n.settling_time_s <= 0.02
    assert n.static_error < 1e-12
    q, g = des.imc_controller, des.internal_model
    assert abs(q.dc_gain() * g.dc_gain() - 1.0) < 1e-12
    assert g.b[0] == 0.0 and g.a[0] == 1.0
    assert abs(g.dc_gain() - 1.0) < 1e-12
    assert des.filter_order == 1  # D_y and D_z are biproper: F/D_- is proper with a first-order F
    # the nominal closed loop is exactly F(z) Ĝ₊(z)
    from scipy.signal import lfilter

    ref = lfilter(des.noninvertible.b, des.noninvertible.a, lfilter(des.filter.b, des.filter.a, np.ones(400)))
    np.testing.assert_allclose(n.response[:400], ref, atol=1e-9)


def test_nmp_zero_of_d_y_gives_an_undershoot_and_d_z_none(paper_full):
    y, z = paper_full["y"], paper_full["z"]
    assert y.allpass_zeros.size == 1 and y.allpass_zeros[0].real > 1.0  # image of the zero at +3601 rad/s
    assert 0.005 < y.nominal.undershoot < 0.05
    assert z.allpass_zeros.size == 0 and z.removed_zeros.size == 0
    assert z.nominal.undershoot == 0.0
    # with no NMP zero and n = 1 the nominal response is the sampled first order: 1 - exp(-kT/tau)
    k = np.arange(200)
    np.testing.assert_allclose(z.nominal.response[:200], 1.0 - np.exp(-k * TS / z.tau_s), atol=1e-9)
    assert z.tau_s == pytest.approx(0.02 / math.log(20.0), rel=1e-6)


def test_all_pass_keeps_the_robustness_figure_at_least_one(paper_full):
    for des in paper_full.values():
        r = des.robustness
        assert r.min_tolerated >= 1.0 - 1e-9
        t = np.abs(des.imc_controller.freqresp(r.omega_rad_s, TS) * des.internal_model.freqresp(r.omega_rad_s, TS))
        np.testing.assert_allclose(r.tolerated, 1.0 / t, rtol=1e-12)


@pytest.mark.parametrize("axis", ["y", "z"])
def test_static_design_is_predicted_at_about_30ms_and_flagged(axis):
    des = design_imc(paper_dynamics()[axis], 0.02, TS, design="static", axis=axis)
    assert des.tau_s == pytest.approx(0.02 / math.log(20.0))  # the paper's 20/3 ms in the 5 % band
    assert not des.nominal.meets_spec
    assert 0.027 < des.nominal.settling_time_s < 0.033
    assert "poles of D" in des.nominal.reason
    assert des.nominal.static_error < 1e-12
    np.testing.assert_allclose(des.imc_controller.b, des.filter.b)  # Q = F / K with K = 1


def test_static_design_reason_names_the_slow_pole_the_response_shows():
    """A fit's near pole/zero pair at -40 rad/s barely shows; the static design is slow because of -172."""
    d = Dynamics(zeros=[-40.4, -7461.0], poles=[-40.0, -172.0, -2328.0])
    des = design_imc(d, 0.02, TS, design="static")
    assert not des.nominal.meets_spec
    assert "-172 rad/s" in des.nominal.reason and "-40 rad/s" not in des.nominal.reason


def test_synthesize_static_warns_and_records_the_reason():
    with pytest.warns(PiezoIdentWarning, match="settles in 3"):
        res = synthesize_controller(paper_model(), 0.02, design="static")
    assert not res.meets_spec
    d = res.controller.to_dict()
    assert d["design"]["method"] == "static" and d["design"]["meets_spec"] is False
    assert d["axes"]["y"]["nominal"]["meets_spec"] is False


def test_closed_loop_on_the_nonlinear_axis_matches_the_nominal_prediction():
    """Compensator + Q + Ĝ against the PI hysteresis and D(s) of the paper cantilever, no noise."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        res = synthesize_controller(paper_model(), 0.02, decouple="off")  # one axis at a time: no cross terms
    plant = paper_cantilever()
    for ax, step in (("y", 23.0), ("z", 11.0)):
        path = plant.direct(ax)
        n = 400
        r = np.full(n, step)
        out = closed_loop(res.controller.axes[ax], path.hysteresis, path.dynamics, r, TS)
        nominal = step * res.designs[ax].nominal.response[:n]
        np.testing.assert_allclose(out["m"], nominal, atol=1e-9 * step)
        assert np.all(np.abs(out["u"]) < 10.0)  # no saturation: the prediction applies
        m = step_metrics(out["m"], TS, reference=step, final=step)
        assert abs(m.settling_time_s - 0.02) <= TS
        # the reference replay of the controller gives the same voltages for the same measurements
        rep = res.controller.replay({ax: r}, {ax: out["m"]})
        np.testing.assert_allclose(rep["u"][ax], out["u"], atol=1e-12)


def test_robust_to_poles_20_percent_off_and_the_figure_predicts_it():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        res = synthesize_controller(paper_model(), 0.02, decouple="off")  # one axis at a time: no cross terms
    true = paper_cantilever()
    for ax in ("y", "z"):
        d = true.direct(ax).dynamics
        off = Dynamics(zeros=d.zeros, poles=d.poles * 1.2)
        des = res.designs[ax]
        err = model_error(d, off, des.robustness.omega_rad_s, TS)
        assert des.robustness.tolerates(err)
        step = 10.0
        out = closed_loop(res.controller.axes[ax], true.direct(ax).hysteresis, off, np.full(1500, step), TS)
        m = step_metrics(out["m"], TS, reference=step)
        assert m.static_error < 1e-6
        assert m.settling_time_s < 0.05


def test_uncertainty_from_the_fit_is_compared_with_the_tolerated_error():
    d = paper_dynamics()["y"]
    small = Dynamics(zeros=d.zeros, poles=d.poles,
                     extra={"uncertainty": {"poles_std": [[0.02 * abs(p), 0.0] for p in d.poles],
                                            "zeros_std": [[0.02 * abs(z), 0.0] for z in d.zeros]}})
    large = Dynamics(zeros=d.zeros, poles=d.poles, extra={"poles_std": [[0.5 * abs(p), 0.0] for p in d.poles]})
    rs = design_imc(small, 0.02, TS).robustness
    rl = design_imc(large, 0.02, TS).robustness
    assert rs.uncertainty is not None and rl.uncertainty is not None
    assert rs.margin > 1.0
    assert rl.margin < rs.margin
    j = int(np.argmin(rs.tolerated / np.where(rs.uncertainty > 0, rs.uncertainty, np.inf)))
    assert rs.margin == pytest.approx(rs.tolerated[j] / rs.uncertainty[j])
    # one pole perturbed by +1 std gives an error no larger than the combined 1-sigma figure
    one = Dynamics(zeros=d.zeros, poles=[d.poles[0] * 1.02, d.poles[1]])
    assert np.all(model_error(d, one, rs.omega_rad_s, TS) <= rs.uncertainty + 1e-12)
    # no uncertainty stated: no margin
    assert design_imc(d, 0.02, TS).robustness.margin is None


# --------------------------------------------------------------------------- made-up plants
def _plant(kind: str, scale: float) -> Dynamics:
    if kind == "first":
        return Dynamics(zeros=[], poles=[-300.0 * scale])
    if kind == "three-pole":
        return Dynamics(zeros=[], poles=[-300.0 * scale, -2000.0 * scale, -5000.0])
    if kind == "nmp":
        return Dynamics(zeros=[2500.0 * scale], poles=[-400.0 * scale, -3000.0])
    raise AssertionError(kind)


@settings(max_examples=25, deadline=None)
@given(kind=st.sampled_from(["first", "three-pole", "nmp"]), spec_ms=st.sampled_from([10.0, 20.0, 50.0]),
       scale=st.floats(0.5, 2.0))
def test_made_up_plants_meet_their_specs(kind, spec_ms, scale):
    d = _plant(kind, scale)
    spec = spec_ms * 1e-3
    des = design_imc(d, spec, TS)
    n = des.nominal
    assert n.meets_spec
    assert spec - TS <= n.settling_time_s <= spec
    assert abs(des.imc_controller.dc_gain() * des.internal_model.dc_gain() - 1.0) < 1e-12
    assert abs(des.noninvertible.dc_gain() - 1.0) < 1e-12
    assert des.filter_order == max(1, d.relative_degree)
    assert np.all(np.abs(des.imc_controller.poles()) < 1.0)  # Q is stable
    if kind == "nmp":
        assert des.allpass_zeros.size == 1 and n.undershoot > 0.0
        assert des.robustness.min_tolerated >= 1.0 - 1e-9


def test_zeros_beyond_nyquist_do_not_lower_the_filter_order():
    # A step fit of a 0/2 plant (poles -3000, -400 rad/s, 10 kHz) with the default 2/2 orders put a
    # poorly determined zero pair at 86 krad/s, 2.7 times the Nyquist frequency: counted, it made F
    # first order and the voltage of a full-range step 28 V instead of the true plant's 10 V.
    ts = 1e-4
    truth = Dynamics(zeros=[], poles=[-3000.0, -400.0])
    fitted = Dynamics(zeros=[complex(1819, 86104), complex(1819, -86104)], poles=[-3006.0, -400.0])
    assert filter_order(fitted, ts) == filter_order(truth, ts) == 2
    assert filter_order(fitted, 0.1 * ts) == 1  # at 100 kHz the zeros are inside the band and count
    nyq = np.array([0.999 * math.pi / ts])
    q_true = abs(design_imc(truth, 0.01, ts).imc_controller.freqresp(nyq, ts)[0])
    des = design_imc(fitted, 0.01, ts)
    assert des.filter_order == 2 and des.nominal.meets_spec
    # the far zeros change |D| by under 6 % in the band: Q's gain at Nyquist is the true plant's within that
    assert abs(des.imc_controller.freqresp(nyq, ts)[0]) == pytest.approx(q_true, rel=0.06)


def test_messages_that_compare_two_numbers_show_the_difference():
    assert format_apart(20.0379, 20.0) == ("20.04", "20")
    assert format_apart(10.0003, 10.0) == ("10.0003", "10")
    assert format_apart(30.2, 20.0) == ("30.2", "20")
    # a resonance (zeta 0.2 at 2500 rad/s) under the static design misses 20 ms by 0.04 ms: the reason
    # used to read "settles in 20 ms, not 20 ms"
    wn, zeta = 2500.0, 0.2
    d = Dynamics([], [complex(-zeta * wn, s * wn * math.sqrt(1 - zeta**2)) for s in (1, -1)])
    des = design_imc(d, 0.02, TS, design="static")
    assert not des.nominal.meets_spec and 0.02 < des.nominal.settling_time_s < 0.0201
    assert "settles in 20.04 ms, not 20 ms" in des.nominal.reason


@pytest.mark.parametrize("seed", [3, 4, 10])
def test_a_nearly_cancelling_pole_zero_pair_does_not_fake_a_robustness_problem(seed):
    # a first-order device (pole -250 rad/s) fitted with the default 2/2: a zero and a pole land
    # together (e.g. -35 and -35 rad/s), each with a std near 100 % but moving together. Perturbed one by
    # one they claimed a model error beyond 1/|T| (margin 0.009-0.6: "robust stability is not guaranteed");
    # the joint covariance written by fit-dynamics keeps the cancellation, and its 1-sigma band holds the
    # true error (measured within 2.2 sigma over 12 noise seeds; 4 allowed)
    from _first_order_step import TRUTH as truth, first_order_step
    from piezo_ident.identify.dynamics import StepFit

    u, y = first_order_step(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        fit = StepFit(2, 2).fit((u, y, TS))
    sec = fit.section()
    cov = sec["uncertainty"]["covariance"]
    stds = {("zero", i): s for i, s in enumerate(sec["uncertainty"]["zeros_std"])}
    stds.update({("pole", i): s for i, s in enumerate(sec["uncertainty"]["poles_std"])})
    for k, (kind, i, part) in enumerate(cov["parameters"]):
        assert math.sqrt(cov["matrix"][k][k]) == pytest.approx(stds[kind, i][part == "im"], rel=1e-9)
    d = Dynamics.from_dict(sec)
    rob = design_imc(d, 0.02, TS).robustness
    assert rob.margin > 1.0
    band = rob.omega_rad_s < 0.5 * math.pi / TS
    err = model_error(d, truth, rob.omega_rad_s, TS)
    assert np.all(err[band] <= 4.0 * rob.uncertainty[band])
    sec["uncertainty"].pop("covariance")  # the per-root stds alone: the old, overstated figure
    assert design_imc(Dynamics.from_dict(sec), 0.02, TS).robustness.margin < 1.0


def test_delay_and_static_gain_enter_the_internal_model():
    d = Dynamics(zeros=[], poles=[-500.0])
    g = internal_model_tf(d, TS, static_gain=2.0, delay_samples=3)
    assert np.all(g.b[:4] == 0.0) and g.b[4] != 0.0
    assert g.dc_gain() == pytest.approx(2.0, rel=1e-14)
    des = design_imc(d, 0.02, TS, static_gain=2.0, delay_samples=3)
    assert des.nominal.meets_spec
    assert abs(des.imc_controller.dc_gain() * 2.0 - 1.0) < 1e-12
    # the nominal response cannot move before the delay: 1 sensor sample + 3 samples
    assert np.all(des.nominal.response[:4] == 0.0) and des.nominal.response[4] > 0.0


# --------------------------------------------------------------------------- step metrics
def test_step_metrics_first_order_and_second_order():
    tau = 5e-3
    t = np.arange(2000) * TS
    m = step_metrics(1.0 - np.exp(-t / tau), TS, final=1.0)
    assert m.settling_time_s == pytest.approx(tau * math.log(20.0), abs=TS / 20)  # interpolated
    assert m.overshoot == 0.0 and m.undershoot == 0.0
    zeta, wn = 0.3, 500.0
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))
    m2 = step_metrics(y, TS, final=1.0)
    assert m2.overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), abs=2e-3)
    neg = step_metrics(-2.0 * y, TS, reference=-2.0, final=-2.0)
    assert neg.overshoot == pytest.approx(m2.overshoot, rel=1e-12)
    assert step_metrics(np.zeros(10), TS, final=1.0).settling_time_s == math.inf


# --------------------------------------------------------------------------- errors and warnings
def test_too_short_spec_is_refused():
    with pytest.raises(ModelError, match="sample periods"):
        design_imc(paper_dynamics()["y"], (MIN_SETTLING_SAMPLES - 1) * TS, TS)


def test_spec_the_non_invertible_part_cannot_reach_is_refused():
    d = Dynamics(zeros=[], poles=[-500.0])
    with pytest.raises(ModelError, match="cannot be reached"):
        design_imc(d, 0.004, TS, delay_samples=30)


def test_bad_arguments():
    d = paper_dynamics()["z"]
    with pytest.raises(ModelError, match="unknown IMC design"):
        design_imc(d, 0.02, TS, design="fancy")
    with pytest.raises(ModelError, match="band"):
        design_imc(d, 0.02, TS, settling_band=5.0)
    with pytest.raises(ModelError, match="positive"):
        design_imc(d, -0.02, TS)


def test_voltage_limits_make_a_too_fast_spec_an_error():
    model = paper_model()
    for ax in ("y", "z"):  # a slow actuator: asking for 2 ms needs far more than 10 V
        model["axes"][ax]["dynamics"] = Dynamics(zeros=[], poles=[-20.0]).to_dict()
    with pytest.raises(ModelError, match="voltage limits"):
        synthesize_controller(model, 0.01)
    # with the limits in the loop (version 3) the spec is safe: a warning that names the steps that reach it
    with pytest.warns(PiezoIdentWarning, match="no windup"):
        res = synthesize_controller(model, 0.01, forward=True)
    assert res.controller.version == 3


def test_full_range_saturation_is_a_warning_with_numbers():
    with pytest.warns(PiezoIdentWarning, match=r"only steps up to [0-9.]+ µm"):
        res = synthesize_controller(paper_model(), 0.02)
    v = res.designs["z"].voltage
    assert not v.within_limits and 0.5 * v.step_um < v.max_step_um < v.step_um


def test_a_full_range_step_that_grazes_the_limit_is_not_a_warning():
    # poles -3000, -400 rad/s at 10 kHz, 10 ms: the full-range step aims exactly at the output of +10 V and
    # its voltage overshoots it by 3 mV, so 99.97 % of the range reaches the spec. That was a warning
    # ("asks for 10 V ... beyond the [-10, 10] V limits; only steps up to 30 µm (100 % of the range)")
    import dataclasses

    from piezo_ident.simulate.plant import PlantPath

    plant = paper_cantilever(sample_time_s=1e-4)
    paths = dict(plant.paths)
    paths[("z", "z")] = PlantPath(paths[("z", "z")].hysteresis, Dynamics([], [-3000.0, -400.0]))
    model = dataclasses.replace(plant, paths=paths).to_model()
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always", PiezoIdentWarning)
        res = synthesize_controller(model, 0.01)
    v = res.designs["z"].voltage
    assert not v.within_limits and 1.0 - 1e-3 < v.max_step_um / v.step_um < 1.0  # recorded as it is
    assert not any(str(w.message).startswith("axis z: a full-range step") for w in rec)
    assert any(str(w.message).startswith("axis y: a full-range step") for w in rec)  # 19.9 V: still said


def test_not_invertible_hysteresis_is_a_model_error():
    model = paper_model()
    model["axes"]["y"]["hysteresis"]["weights"][0] = -1.0
    with pytest.raises(ModelError, match="cannot be inverted"):
        synthesize_controller(model, 0.02)


@pytest.mark.filterwarnings("ignore:.*full-range step")
def test_sample_time_from_the_model_or_given():
    model = paper_model()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        assert synthesize_controller(model, 0.02).controller.sample_time_s == TS
    with pytest.warns(PiezoIdentWarning, match="resampled"):
        res = synthesize_controller(model, 0.02, sample_time_s=1e-4)
    assert res.controller.sample_time_s == 1e-4 and res.meets_spec
    for ax in ("y", "z"):
        del model["axes"][ax]["sensor"]["sample_time"]
    with pytest.raises(ModelError, match="sample time"):
        synthesize_controller(model, 0.02)
    model["axes"]["y"]["dynamics"]["sample_time"] = 2e-4
    model["axes"]["z"]["dynamics"]["sample_time"] = 1e-4
    with pytest.raises(ModelError, match="different sample times"):
        synthesize_controller(model, 0.02)


def test_controller_round_trips_with_the_design_record(tmp_path):
    from piezo_ident.control.controller import load_controller, save_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        res = synthesize_controller(paper_model(), 0.02)
    path = tmp_path / "c.json"
    save_controller(res.controller, path)
    c = load_controller(path)
    assert isinstance(c, Controller)
    assert c.extra["design"]["method"] == "full" and c.extra["design"]["domain"] == "discrete"
    ax = c.axes["y"]
    for key in ("design", "continuous_time", "nominal", "robustness", "voltage_demand"):
        assert key in ax.extra
    np.testing.assert_array_equal(ax.imc_controller.b, res.controller.axes["y"].imc_controller.b)
    # the compensator is the exact inverse of the model hysteresis
    h = PIModel.from_dict(paper_model()["axes"]["y"]["hysteresis"])
    v = np.concatenate([np.linspace(0, 25, 200), np.linspace(25, 5, 200)])
    np.testing.assert_allclose(h.output(ax.compensator.output(v)), v, atol=1e-12)


def test_continuous_forms_are_consistent_and_the_file_matches_the_schema(tmp_path):
    import jsonschema

    from piezo_ident.control.controller import controller_schema, save_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        res = synthesize_controller(paper_model(), 0.02)
    path = tmp_path / "c.json"
    save_controller(res.controller, path)
    doc = json.loads(path.read_text())
    jsonschema.Draft202012Validator(controller_schema()).validate(doc)
    s = np.array([30.0j, 500.0 + 2000.0j, -100.0 + 9000.0j])
    for ax in ("y", "z"):
        ct = doc["axes"][ax]["continuous_time"]
        ev = lambda tf: np.polyval(tf["num"], s) / np.polyval(tf["den"], s)  # noqa: E731
        np.testing.assert_allclose(ev(ct["D"]), paper_dynamics()[ax](s), rtol=1e-9)
        np.testing.assert_allclose(ev(ct["D_plus"]) * ev(ct["D_minus"]), ev(ct["D"]), rtol=1e-9)
        jw = np.array([1j, 300j, 5e4j])
        ap = np.polyval(ct["D_plus"]["num"], jw) / np.polyval(ct["D_plus"]["den"], jw)
        np.testing.assert_allclose(np.abs(ap), 1.0, rtol=1e-12)  # all-pass on the imaginary axis
        np.testing.assert_allclose(ev(ct["Q"]) * ev(ct["D_minus"]), ev(ct["F"]), rtol=1e-9)  # Q = F / (K D_-)
        tau = doc["axes"][ax]["design"]["tau"]
        np.testing.assert_allclose(ev(ct["F"]), 1.0 / (tau * s + 1.0), rtol=1e-12)


def test_uncertainty_beyond_the_tolerated_error_warns():
    model = paper_model()
    dyn = model["axes"]["z"]["dynamics"]
    # badly determined poles (-1992 +- 1900 and -165 +- 160 rad/s), in the layout fit-dynamics writes
    dyn["uncertainty"] = {"zeros_std": [[0.0, 0.0], [0.0, 0.0]], "poles_std": [[1900.0, 0.0], [160.0, 0.0]]}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = synthesize_controller(model, 0.02)
    r = res.designs["z"].robustness
    assert r.margin is not None and r.margin < 1.0
    assert any("robust stability is not guaranteed" in str(w.message) for w in caught)
    assert res.designs["y"].robustness.margin is None


@pytest.mark.parametrize("key,value,needle", [
    ("compensated_gain", "abc", "compensated_gain must be a number"),
    ("compensated_gain", [1.0], "compensated_gain must be a number"),
    ("voltage_limits", [-10.0, math.inf], "voltage_limits must be"),
    ("voltage_limits", [10.0, -10.0], "voltage_limits must be"),
    ("voltage_limits", [-10.0, 0.0, 10.0], "axes/y/voltage_limits: it has 3 entries where at most 2"),
])
def test_bad_axis_entries_are_one_model_error(key, value, needle):
    model = paper_model()
    model["axes"]["y"][key] = value
    with pytest.raises(ModelError, match=needle):
        synthesize_controller(model, 0.02)
