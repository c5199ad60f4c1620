"""StepFit: recovery of known D(s) from simulated steps, uncertainty calibration, bad inputs.

Tolerances: a pole/zero is compared with the truth both in % (the acceptance of issue 4) and in
units of the standard deviation the fit reports (the fit must not be confidently wrong).  One
0.2 s step at 5 kHz with 20 nm noise pins the slow pole to ~0.05 % but the fast pole only to
~3-5 % (one standard deviation; the fast transient lasts ~10 samples): the 2 % claim for every
pole is tested on records with several steps, as an experimenter would record them.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from piezo_ident.models.dynamics import Dynamics, paper_dynamics, sensor_tf_coefficients
from piezo_ident.identify.dynamics import StepFit, StepRecord, fit_step_dynamics
from piezo_ident.identify.dynamics.layout import Layout
from piezo_ident.errors import FitError, InputError, NotFittedError, PiezoIdentWarning
from piezo_ident.simulate.plant import paper_cantilever
from piezo_ident.identify.steps import estimate_quantum, find_steps

TS = 2e-4
DATASET = Path(__file__).resolve().parents[1] / "datasets" / "paper-cantilever"


def simulate_steps(dyn: Dynamics, levels_v, segment: int = 250, baseline: int = 100, gain_um_per_v: float = 3.0,
                   noise_um: float = 0.02, quantum_um: float = 0.01, seed: int = 0, y0_um: float = 0.7):
    """Sensor samples of baseline + K·D(s)·U for a staircase input (contract sensor convention)."""
    from scipy.signal import lfilter

    u = np.concatenate([np.zeros(baseline)] + [np.full(segment, lv) for lv in levels_v])
    b, a = dyn.sensor_tf(TS)
    y = y0_um + gain_um_per_v * lfilter(b, a, u)
    rng = np.random.default_rng(seed)
    y = y + rng.normal(0.0, noise_um, y.size)
    if quantum_um:
        y = np.round(y / quantum_um) * quantum_um
    return u, y


def paper_step(axis: str, seed: int, n: int = 1000, levels=None, segment: int = 200):
    """The paper's experiment on the simulated cantilever: 10 V step(s) of the axis, the other at 0 V."""
    plant = paper_cantilever()
    k = np.arange(n)
    if levels is None:
        u = np.where(k >= 100, 10.0, 0.0)
    else:
        u = np.where(k < 100, 0.0, np.asarray(levels)[np.minimum((k - 100) // segment, len(levels) - 1)])
    inputs = {"y": np.zeros(n), "z": np.zeros(n)}
    inputs[axis] = u
    return u, plant.simulate(inputs, np.random.default_rng(seed))


def true_secant_gain(axis: str, du: float = 10.0) -> float:
    h = paper_cantilever().direct(axis).hysteresis
    return float(h.output(np.array([0.0, du]))[-1] - h.output(np.array([0.0]))[0]) / du


def assert_roots_close(fitted, fitted_std, truth, rel_tol=None, n_sigma=4.0):
    """Match each true root to the nearest fitted one; check % and sigma distance."""
    fitted = np.asarray(fitted)
    for r in truth:
        i = int(np.argmin(np.abs(fitted - r)))
        err = abs(fitted[i] - r)
        sd = np.hypot(fitted_std[i].std_re, fitted_std[i].std_im)
        assert err <= n_sigma * sd + 1e-9 * abs(r), (r, fitted[i], sd)
        if rel_tol is not None:
            assert err <= rel_tol * abs(r), (r, fitted[i], err / abs(r))


# --------------------------------------------------------------------------- the sampled model


@settings(max_examples=40, deadline=None)
@given(nz=st.integers(0, 3), extra=st.integers(0, 2), omega=st.floats(50.0, 20000.0),
       theta=st.lists(st.floats(-2.5, 2.5), min_size=8, max_size=8))
@example(nz=3, extra=2, omega=16974.0, theta=[0.0, 2.5, 2.0, 0.0, 0.0, 0.0, 0.0, 2.0])   # scipy off by 1.7e-7
def test_parametrisation_is_stable_has_unit_dc_gain_and_the_exact_zoh_sensor_model(nz, extra, omega, theta):
    npl = max(nz, 1) + extra
    lay = Layout(nz, npl, omega, 1, 1)
    th = np.concatenate([theta[:npl], theta[npl: npl + nz] if nz else [], [0.0, 1.0]])[: lay.size]
    th = np.concatenate([th, np.zeros(lay.size - th.size)])
    num, den = lay.tf_s(th)
    assert num[-1] / den[-1] == pytest.approx(1.0, rel=1e-12)          # D(0) = 1 by construction
    poles = lay.poles(th[lay.den_slice])
    assert np.all(poles.real < 0)                                       # stable by construction
    np.testing.assert_allclose(np.real(np.poly(poles)), den, rtol=1e-9)        # they are the roots of den
    b1, a1 = lay.sensor_tf(th, TS)
    b2, a2 = sensor_tf_coefficients(num, den, TS)
    assert b1[0] == 0.0
    np.testing.assert_allclose(a1, np.real(np.poly(np.exp(poles * TS))), rtol=1e-12, atol=1e-15)
    # scipy's a comes from the eigenvalues of its expm, which lose ~1e-8 on badly conditioned 5-pole
    # examples (scipy warns BadCoefficients there); the exact check is the one against exp(p T) above
    # (a pole at exp(p T) ~ 1e-17 leaves a last coefficient ~1e-17 that scipy's expm rounds to an exact 0,
    # which sensor_tf_coefficients trims: compare with zeros appended)
    size = max(a1.size, a2.size)
    np.testing.assert_allclose(np.pad(a1, (0, size - a1.size)), np.pad(a2, (0, size - a2.size)), atol=1e-6)
    # the sampled step responses (what the fit compares with the data) agree with cont2discrete's
    from scipy.signal import lfilter

    s1, s2 = lfilter(b1, a1, np.ones(60)), lfilter(b2, a2, np.ones(60))
    assert s1[0] == 0.0 and s2[0] == 0.0
    scale = max(1.0, np.max(np.abs(s2)))
    exact = _sampled_step_by_residues(num, den, poles, TS, 60)
    if exact is None:       # poles too close for the residue formula to be a reference
        np.testing.assert_allclose(s1, s2, atol=1e-6 * scale)
    else:
        # a step is exact under ZOH, so the samples are the continuous step response at kT: the
        # compiled model agrees to rounding; cont2discrete's expm loses up to ~2e-7 on badly
        # conditioned 5-pole examples (hypothesis found 1.7e-7 at poles -8487±58634j, -123081, -2341, -16974)
        np.testing.assert_allclose(s1, exact, atol=1e-10 * scale)
        np.testing.assert_allclose(s2, exact, atol=1e-6 * scale)


def _sampled_step_by_residues(num, den, poles, ts, n):
    """Step response of num/den at t = kT (0 at k = 0, the sensor being read first), by partial fractions.

    None when two poles are within 1e-3 of their size of each other (the formula is then ill-conditioned).
    """
    poles = np.asarray(poles, dtype=complex)
    sep = min((abs(a - b) / max(abs(a), abs(b)) for i, a in enumerate(poles) for b in poles[i + 1:]), default=1.0)
    if sep < 1e-3:
        return None
    k = np.arange(n)
    y = np.full(n, np.polyval(num, 0.0) / np.polyval(den, 0.0), dtype=complex)
    for i, p in enumerate(poles):
        residue = np.polyval(num, p) / (den[0] * np.prod([p - q for j, q in enumerate(poles) if j != i]))
        y += residue / p * np.exp(p * k * ts)
    y = y.real
    y[0] = 0.0
    return y


# --------------------------------------------------------------------------- the paper's experiment


@pytest.mark.parametrize("axis", ["y", "z"])
def test_paper_single_step_recovers_eq8(axis):
    u, m = paper_step(axis, seed=11)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        f = StepFit(2, 2).fit((u, m[axis], TS))
    truth = paper_dynamics()[axis]
    d = f.dynamics_
    assert d(0.0).real == pytest.approx(1.0, abs=1e-12)
    assert f.metrics_.fit_percent >= 99.0
    # slow pole: a fraction of a percent; the fast one within 4 reported sigma and 10 %
    slow = d.poles[np.argmin(np.abs(d.poles))]
    assert abs(slow - truth.poles[np.argmin(np.abs(truth.poles))]) < 0.005 * 170
    assert_roots_close(d.poles, f.poles_std_, truth.poles, rel_tol=0.10)
    assert abs(f.static_gain_ - true_secant_gain(axis)) < 5 * f.static_gain_std_ + 1e-3
    assert f.noise_std_um_ == pytest.approx(0.02, rel=0.1)
    assert f.quantum_um_ == pytest.approx(0.01, rel=1e-6)
    if axis == "y":
        nmp = d.zeros[d.zeros.real > 0]
        assert nmp.size == 1 and abs(nmp[0].imag) == 0          # the +3601 zero, right sign
        assert_roots_close(d.zeros, f.zeros_std_, truth.zeros)        # far zero: ~12 % std from one step
    else:
        complex_found = np.all(np.abs(d.zeros.imag) > 0)
        warned = any("do not determine" in str(w.message) for w in caught)
        assert complex_found or warned
        if complex_found:
            assert_roots_close(d.zeros, f.zeros_std_, truth.zeros)


@pytest.mark.parametrize("axis", ["y", "z"])
def test_paper_square_wave_40_steps_poles_within_2_percent(axis):
    levels = [10.0, 0.0] * 20
    u, m = paper_step(axis, seed=5, n=100 + 200 * len(levels), levels=levels)
    f = StepFit().fit((u, m[axis], TS))
    truth = paper_dynamics()[axis]
    assert len(f.steps_[0]) == 40
    assert f.metrics_.fit_percent >= 99.0
    assert_roots_close(f.dynamics_.poles, f.poles_std_, truth.poles, rel_tol=0.02)
    assert_roots_close(f.dynamics_.zeros, f.zeros_std_, truth.zeros, rel_tol=0.06)
    if axis == "y":
        assert np.sum(f.dynamics_.zeros.real > 0) == 1
    else:
        assert np.all(np.abs(f.dynamics_.zeros.imag) > 0.5 * 3124.66)
    # up and down steps of a hysteretic plant have different secant gains: each its own amplitude
    amps = f.amplitudes_um_
    assert np.all(amps[0::2] > 0) and np.all(amps[1::2] < 0)


def test_several_files_fitted_together_share_d():
    d = paper_dynamics()["y"]
    recs = [StepRecord(*simulate_steps(d, [lv], segment=900, gain_um_per_v=g, seed=s, y0_um=y0), TS, f"r{s}")
            for s, (lv, g, y0) in enumerate([(10.0, 3.0, 0.5), (5.0, 2.6, -1.0), (-8.0, 3.2, 2.0)])]
    one = StepFit().fit(recs[0])
    three = StepFit().fit(recs)
    assert len(three.steps_) == 3 and [len(s) for s in three.steps_] == [1, 1, 1]
    np.testing.assert_allclose(three.baselines_um_, [0.5, -1.0, 2.0], atol=0.01)
    np.testing.assert_allclose(three.amplitudes_um_, [30.0, 13.0, -25.6], rtol=2e-3)
    fast = lambda f: max(f.poles_std_, key=lambda r: abs(r.value)).std_re  # noqa: E731
    assert fast(three) < fast(one)
    assert_roots_close(three.dynamics_.poles, three.poles_std_, d.poles, rel_tol=0.04)


# --------------------------------------------------------------------------- plants the tests make up


MADE_UP = {
    "first order": (Dynamics([], [-300.0]), 0, 1),
    "three poles, complex pair": (Dynamics([-5000.0], [-200.0, -1500 + 2500j, -1500 - 2500j]), 1, 3),
    "light damping": (Dynamics([-2000.0], [-500 + 3000j, -500 - 3000j]), 1, 2),
    "NMP zero, real poles": (Dynamics([4000.0], [-400.0, -3000.0]), 1, 2),
    "two real zeros": (Dynamics([-900.0, -6000.0], [-250.0, -1200.0]), 2, 2),
}


@pytest.mark.parametrize("name", list(MADE_UP))
def test_made_up_plants_recovered(name):
    dyn, nz, npl = MADE_UP[name]
    u, y = simulate_steps(dyn, [10.0, 0.0] * 5, segment=250, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", PiezoIdentWarning)     # well-determined: no warning expected
        f = StepFit(nz, npl).fit((u, y, TS))
    assert f.metrics_.fit_percent >= 99.0
    assert_roots_close(f.dynamics_.poles, f.poles_std_, dyn.poles, rel_tol=0.02)
    assert_roots_close(f.dynamics_.zeros, f.zeros_std_, dyn.zeros, rel_tol=0.05)
    assert f.static_gain_ == pytest.approx(3.0, rel=1e-3)
    assert f.dynamics_(0.0).real == pytest.approx(1.0, abs=1e-12)


def test_reported_std_matches_the_scatter_over_noise_realisations():
    # 20 independent paper steps of D_y: the Jacobian std of the fast pole is the real scatter
    truth = -2328.0
    est, sd = [], []
    for seed in range(20):
        u, m = paper_step("y", seed=200 + seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            f = StepFit().fit((u, m["y"], TS))
        i = int(np.argmax(np.abs(f.dynamics_.poles)))
        est.append(f.dynamics_.poles[i].real)
        sd.append(f.poles_std_[i].std_re)
    est, sd = np.array(est), np.array(sd)
    scatter = est.std(ddof=1)
    assert 0.6 < np.mean(sd) / scatter < 1.6                     # sampling error of a 20-sample std ~ 16 %
    assert abs(est.mean() - truth) < 3 * scatter / np.sqrt(est.size)   # no bias beyond the noise


# --------------------------------------------------------------------------- the embedded dataset


def test_embedded_dataset_against_truth_json():
    from piezo_ident.io.recording import load_axis_data

    truth = json.loads((DATASET / "truth.json").read_text())
    for axis in ("y", "z"):
        data = load_axis_data(DATASET / f"step_{axis}_10V.csv.gz", axis)
        res = fit_step_dynamics(data)
        f, sec = res.fitter, res.section
        true = Dynamics.from_dict(truth["axes"][axis]["dynamics"])
        assert sec["metrics"]["fit_percent"] >= 99.0
        assert_roots_close(f.dynamics_.poles, f.poles_std_, true.poles, rel_tol=0.06)
        assert_roots_close(f.dynamics_.zeros, f.zeros_std_, true.zeros, rel_tol=0.35)
        slow = np.min(np.abs(f.dynamics_.poles))
        assert slow == pytest.approx(np.min(np.abs(true.poles)), rel=0.005)
        assert sec["static_gain"] == pytest.approx(true_secant_gain(axis), rel=1e-3)
        assert sec["noise_std_um"] == pytest.approx(truth["axes"][axis]["sensor"]["noise_std_um"], rel=0.1)
        assert sec["quantum_um"] == pytest.approx(truth["axes"][axis]["sensor"]["quantum_um"], rel=1e-6)
        assert sec["sample_time"] == pytest.approx(2e-4)
        if axis == "y":
            assert np.sum(f.dynamics_.zeros.real > 0) == 1
    # the cross path U_y -> z: 0.6 µm against 20 nm noise, orders chosen by BIC
    data = load_axis_data(DATASET / "step_y_10V.csv.gz", "z", from_axis="y")
    res = fit_step_dynamics(data, coupling=True)
    true = Dynamics.from_dict(truth["axes"]["z"]["coupling"]["y"]["dynamics"])
    assert res.section["order_selection"]["chosen"] == [0, 2]
    assert_roots_close(res.fitter.dynamics_.poles, res.fitter.poles_std_, true.poles)
    slow = np.min(np.abs(res.fitter.dynamics_.poles))
    assert slow == pytest.approx(180.0, rel=0.05)


# --------------------------------------------------------------------------- steps, noise, quantum


def test_find_steps_levels_times_and_slewed_steps():
    u = np.zeros(1000)
    u[100:] = 10.0
    u[400:403] = [7.0, 4.0, 1.0]     # a slewed step down over 3 samples
    u[403:] = -2.0
    u[700:] = 5.0
    y = np.where(u > 0, 3 * u, 0.0) + np.where(u < 0, 3 * u, 0.0) + 1.0
    steps = find_steps(u, y, TS)
    assert [s.start_index for s in steps] == [100, 400, 700]
    assert [s.end_index for s in steps] == [100, 403, 700]
    assert [s.delta_v for s in steps] == [10.0, -12.0, 7.0]
    assert steps[1].time_s == pytest.approx(400 * TS)
    assert steps[0].baseline_um == pytest.approx(1.0)
    assert [s.static_gain_um_per_v for s in steps] == pytest.approx([3.0, 3.0, 3.0])


def test_quantum_estimate():
    rng = np.random.default_rng(0)
    y = rng.normal(5.0, 0.05, 2000)
    assert estimate_quantum(np.round(y / 0.01) * 0.01) == pytest.approx(0.01, rel=1e-6)
    assert estimate_quantum(np.round(y / 0.004) * 0.004) == pytest.approx(0.004, rel=1e-6)
    assert estimate_quantum(y) == 0.0


def test_slewed_step_fitted_like_the_plant_saw_it():
    from scipy.signal import lfilter

    d = paper_dynamics()["z"]
    u = np.zeros(1100)
    u[100:104] = [2.5, 5.0, 7.5, 10.0]
    u[104:] = 10.0
    b, a = d.sensor_tf(TS)
    y = 3.0 * lfilter(b, a, u) + np.random.default_rng(1).normal(0, 0.02, u.size)
    f = StepFit().fit((u, y, TS))
    assert_roots_close(f.dynamics_.poles, f.poles_std_, d.poles, rel_tol=0.1)
    assert f.metrics_.fit_percent >= 99.0


# --------------------------------------------------------------------------- bad input


def test_no_step_is_a_clear_error():
    with pytest.raises(InputError, match="no step"):
        StepFit().fit((np.zeros(500), np.zeros(500), TS))
    u = 10 * np.sin(np.arange(2000) * 2e-3)
    with pytest.raises(InputError, match="no step"):
        StepFit().fit((u, 3 * u, TS))


def test_step_without_baseline_is_refused():
    u = np.full(800, 10.0)
    u[:2] = 0.0
    with pytest.raises(InputError, match="baseline"):
        StepFit().fit((u, u.copy(), TS))


def test_tiny_step_is_an_error_and_a_small_one_a_warning():
    d = paper_dynamics()["y"]
    u, y = simulate_steps(d, [0.02], segment=900)          # 0.06 µm against 20 nm noise
    with pytest.raises(InputError, match="too small"):
        StepFit().fit((u, y, TS))
    u, y = simulate_steps(d, [0.1], segment=900)           # 0.3 µm: about 15 noise std
    with pytest.warns(PiezoIdentWarning, match="times the noise std"):
        StepFit().fit((u, y, TS))


def test_unsettled_step_warns():
    d = Dynamics([], [-40.0, -900.0])                      # tau = 25 ms, record ends 20 ms after the step
    u, y = simulate_steps(d, [10.0], segment=100)
    with pytest.warns(PiezoIdentWarning, match="does not settle"):
        f = StepFit(0, 2).fit((u, y, TS))
    assert f.unsettled_


def test_orders_the_data_cannot_support():
    d = Dynamics([], [-300.0])
    u, y = simulate_steps(d, [10.0], segment=900)
    with pytest.raises(InputError, match="proper"):
        StepFit(3, 2).fit((u, y, TS))
    with pytest.raises(InputError, match="at least one pole"):
        StepFit(0, 0).fit((u, y, TS))
    with pytest.raises(FitError, match="faster than the sample time"):
        StepFit(0, 3).fit((u, y, TS))                     # two extra poles have nothing to show
    u, y = simulate_steps(d, [10.0], segment=12, baseline=10)
    with pytest.raises(FitError, match="cannot support"):
        StepFit(4, 4).fit((u, y, TS))                     # 11 parameters, 12 samples after the step
    with pytest.warns(PiezoIdentWarning, match="do not determine"):
        u, y = simulate_steps(d, [10.0], segment=900)
        StepFit(2, 2).fit((u, y, TS))                     # zeros and an extra pole of a first-order plant


def test_mixed_sample_times_and_unfitted_use():
    d = Dynamics([], [-300.0])
    u, y = simulate_steps(d, [10.0], segment=400)
    with pytest.raises(InputError, match="sample time"):
        StepFit(0, 1).fit([(u, y, TS), (u, y, 2 * TS)])
    with pytest.raises(InputError, match="sample time"):
        StepFit(0, 1).fit((u, y))
    with pytest.raises(NotFittedError):
        StepFit().validate((u, y, TS))


def test_validation_on_another_recording():
    d = paper_dynamics()["z"]
    u, y = simulate_steps(d, [10.0], segment=900, seed=1)
    u2, y2 = simulate_steps(d, [5.0, -5.0], segment=600, seed=2, gain_um_per_v=2.7)
    res = fit_step_dynamics((u, y, TS), validate=(u2, y2, TS))
    v = res.section["validation"]
    assert v["fit_percent"] >= 99.0
    assert v["residual_rms_um"] == pytest.approx(0.02, rel=0.15)
    assert v["static_gain"] == pytest.approx(2.7, rel=2e-3)
    assert len(v["steps"]) == 2
    json.dumps(res.section, allow_nan=False)             # the section is plain JSON
    # D(s) is continuous-time: it validates on a recording at another sample time
    from scipy.signal import lfilter

    b, a = d.sensor_tf(TS / 2)
    u3 = np.where(np.arange(2000) >= 200, 10.0, 0.0)
    y3 = 3.0 * lfilter(b, a, u3) + np.random.default_rng(3).normal(0, 0.02, u3.size)
    v3 = res.fitter.validate((u3, y3, TS / 2))
    assert v3["fit_percent"] >= 99.0 and v3["steps"][0]["time_s"] == pytest.approx(200 * TS / 2)
    assert "D(s) =" in res.text() and "validation" in res.text()


def test_random_plants_recovered_or_refused_with_reason():
    # 16 plants drawn at random (real/complex poles, LHP/RHP/complex zeros, 3 poles): each fit lands within
    # 4 reported sigma of every true pole with fit >= 99 %, or says why the data cannot support the order
    rng = np.random.default_rng(20261213)
    refused = 0
    for trial in range(16):
        kind = trial % 4
        p1 = -np.exp(rng.uniform(np.log(80), np.log(600)))
        wn, zeta = np.exp(rng.uniform(np.log(400), np.log(3000))), rng.uniform(0.15, 0.7)
        pair = [complex(-zeta * wn, wn * np.sqrt(1 - zeta**2)), complex(-zeta * wn, -wn * np.sqrt(1 - zeta**2))]
        fast = p1 * np.exp(rng.uniform(np.log(3), np.log(15)))
        if kind == 0:
            zeros, poles = [rng.choice([-1, 1]) * rng.uniform(2000, 8000), -rng.uniform(2000, 8000)], [p1, fast]
        elif kind == 1:
            zeros, poles = [-rng.uniform(1000, 8000)], pair
        elif kind == 2:
            wz, zz = rng.uniform(2000, 6000), rng.uniform(0.3, 0.9)
            zeros = [complex(-zz * wz, wz * np.sqrt(1 - zz**2)), complex(-zz * wz, -wz * np.sqrt(1 - zz**2))]
            poles = [p1, fast]
        else:
            zeros, poles = [], [p1] + pair
        dyn = Dynamics(zeros, poles)
        u, y = simulate_steps(dyn, [10.0], segment=max(900, int(6 / abs(p1) / TS)), seed=trial)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            try:
                f = StepFit(len(zeros), len(poles)).fit((u, y, TS))
            except FitError as exc:
                assert "cannot support" in str(exc)
                refused += 1
                continue
        assert f.metrics_.fit_percent >= 99.0, (trial, dyn)
        assert_roots_close(f.dynamics_.poles, f.poles_std_, dyn.poles)
    assert refused <= 2


# --------------------------------------------------------------------------- long step trains


def step_train(n_steps: int, period: int, noise_um: float, quantum_um: float, seed: int, level_v: float = 8.0):
    """The benchmark's recipe: the paper cantilever, input toggling 0 V / level_v every `period` samples."""
    import dataclasses

    plant = dataclasses.replace(paper_cantilever(), noise_std_um={"y": noise_um, "z": noise_um}, quantum_um=quantum_um)
    k = np.arange(2000 + n_steps * period)
    u = np.where(k < 2000, 0.0, np.where(((k - 2000) // period) % 2 == 0, level_v, 0.0))
    return u, plant.simulate({"y": u, "z": 0 * u}, np.random.default_rng(seed))["y"]


def test_long_step_train_fits_few_rows_and_recovers_the_poles_within_1_percent():
    # 20 steps x 10000 samples (202k samples).  At 5 nm noise the fast pole's reported std is ~0.2 %
    # (measured), so 1 % is a 5-sigma claim; the slow one is pinned to ~0.003 %
    u, y = step_train(20, 10_000, noise_um=0.005, quantum_um=0.001, seed=21)
    f = StepFit().fit((u, y, TS))
    truth = paper_dynamics()["y"]
    m = f.metrics_
    assert len(f.steps_[0]) == 20 and m.n_samples == y.size
    assert_roots_close(f.dynamics_.poles, f.poles_std_, truth.poles, rel_tol=0.01)
    assert_roots_close(f.dynamics_.zeros, f.zeros_std_, truth.zeros, rel_tol=0.05)
    # the optimiser saw a bounded number of rows: the transients one by one, block means of the rest
    assert m.n_rows_fitted < 0.06 * y.size
    assert m.n_rows_fitted <= 20 * (m.resolved_samples_per_step + 80) + y.size // 1024 + 10
    assert m.resolved_samples_per_step >= 12 * 29           # 12 time constants of the 172 rad/s pole
    # ... but the reported statistics are over every sample
    resid = f.predictions_[0] - y
    assert f.predictions_[0].size == y.size
    assert m.residual_rms_um == pytest.approx(np.sqrt(np.mean(resid**2)), rel=1e-12)
    assert m.fit_percent == pytest.approx(100 * (1 - np.linalg.norm(resid) / np.linalg.norm(y - y.mean())), abs=1e-9)
    assert f.noise_std_um_ == pytest.approx(0.005, rel=0.05)
    assert f.section()["metrics"]["n_rows_fitted"] == m.n_rows_fitted


@pytest.mark.parametrize("plant", ["paper", "creep"])
def test_row_compression_matches_fitting_every_sample(plant, monkeypatch):
    """The compressed fit against the same fit on every sample (blocks of one sample).

    The block means are an exact linear map of data and model; only within-block detail of the
    settled parts is dropped, so estimates and standard deviations must agree to a small fraction of
    a standard deviation (measured: 1e-5 sigma, std ratio 1 +- 1e-7).  "creep" has a 10 % creep
    with a 20 rad/s pole behind a 2000 rad/s one: the rise time suggests a short transient window,
    the fit finds the slow pole and widens it (12 time constants = 3000 samples).
    """
    import piezo_ident.identify.dynamics.rows as rows

    if plant == "paper":
        u, y = step_train(8, 4000, noise_um=0.02, quantum_um=0.01, seed=8)
        nz, npl = 2, 2
    else:
        from scipy.signal import lfilter

        k = np.arange(500 + 6 * 8000)
        u = np.where(k < 500, 0.0, np.where(((k - 500) // 8000) % 2 == 0, 10.0, 0.0))
        b, a = Dynamics([-22.0], [-20.0, -2000.0]).sensor_tf(TS)
        y = 3.0 * lfilter(b, a, u) + np.random.default_rng(3).normal(0, 0.02, u.size)
        nz, npl = 1, 2
    fast = StepFit(nz, npl).fit((u, y, TS))
    monkeypatch.setattr(rows, "MAX_BLOCK", 1)
    monkeypatch.setattr(rows, "BLOCK_GROWTH", 0.0)
    every = StepFit(nz, npl).fit((u, y, TS))
    assert every.metrics_.n_rows_fitted == y.size
    assert fast.metrics_.n_rows_fitted < 0.4 * y.size
    if plant == "creep":
        assert fast.metrics_.resolved_samples_per_step >= 3000
    for a_roots, b_roots in ((fast.poles_std_, every.poles_std_), (fast.zeros_std_, every.zeros_std_)):
        for ra, rb in zip(sorted(a_roots, key=lambda r: abs(r.value)), sorted(b_roots, key=lambda r: abs(r.value))):
            assert abs(ra.value - rb.value) < 0.01 * rb.std_re
            assert ra.std_re == pytest.approx(rb.std_re, rel=0.01)
    assert abs(fast.static_gain_ - every.static_gain_) < 0.01 * every.static_gain_std_
    assert fast.static_gain_std_ == pytest.approx(every.static_gain_std_, rel=0.01)
    assert fast.metrics_.residual_rms_um == pytest.approx(every.metrics_.residual_rms_um, rel=1e-6)


def test_drift_inflates_the_reported_uncertainty_instead_of_hiding_in_block_means():
    # a slow random-walk drift on a long record: the block means scatter more than white noise of the
    # residual's size implies, so the rows' s^2 (and the stds) must grow, not shrink with the compression
    u, y = step_train(8, 4000, noise_um=0.02, quantum_um=0.0, seed=9)
    clean = StepFit().fit((u, y, TS))
    drift = np.cumsum(np.random.default_rng(10).normal(0, 0.002, y.size))
    drifting = StepFit().fit((u, y + drift - drift.mean(), TS))
    # measured: the all-sample residual RMS grows x2.7, the K std x7.6; an all-sample s^2 alone would
    # give about x2.7, a white-noise view of the block means even less
    rms = lambda f: f.metrics_.residual_rms_um  # noqa: E731
    assert drifting.static_gain_std_ / clean.static_gain_std_ > 1.5 * rms(drifting) / rms(clean)
    slow = lambda f: min(f.poles_std_, key=lambda r: abs(r.value)).std_re  # noqa: E731
    assert slow(drifting) > slow(clean)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n_steps=st.integers(1, 6), slew=st.integers(0, 4),
       resolved=st.integers(3, 60), pole=st.floats(30.0, 3000.0))
def test_row_columns_are_exact_block_means_of_the_filtered_step_inputs(seed, n_steps, slew, resolved, pole):
    # the compressed model against brute force: lfilter every dense normalised step input, average
    # it over each row's block.  Small blocks and slow poles exercise the truncated step response
    import piezo_ident.identify.dynamics.rows as rows
    from scipy.signal import lfilter

    from piezo_ident.identify.steps import step_increments, unit_step_inputs

    rng = np.random.default_rng(seed)
    seg = rng.integers(40, 400, n_steps)
    levels = rng.choice([-1, 1], n_steps) * rng.uniform(2, 8, n_steps)
    u = np.concatenate([np.zeros(30)] + [np.full(s, lv) for s, lv in zip(seg, levels)])
    for k in np.flatnonzero(np.diff(u))[::-1]:      # slew each step over `slew` samples
        u[k + 1: k + 1 + slew] = u[k] + (u[min(k + 1 + slew, u.size - 1)] - u[k]) * np.arange(1, slew + 1) / (slew + 1)
    y = u + rng.normal(0, 0.01, u.size)
    steps = find_steps(u, y, TS)
    rec = StepRecord(u, y, TS)
    prob = rows.Problem([rec], [steps], [step_increments(u, steps)], [0], TS)
    prob.set_rows(resolved)
    b, a = Dynamics([-4 * pole], [-pole, -7 * pole]).sensor_tf(TS)
    original = rows.step_response_cumsum
    rows.step_response_cumsum = lambda b_, a_, n: original(b_, a_, n, first_length=32)   # settles or grows 4x
    try:
        got = prob.step_columns(b, a)
    finally:
        rows.step_response_cumsum = original
    w = unit_step_inputs(u, steps)
    edges = np.concatenate([prob.row_a[0], [u.size]])
    want = np.column_stack([np.add.reduceat(lfilter(b, a, wj), edges[:-1]) / np.diff(edges) for wj in w])
    np.testing.assert_allclose(got, want, atol=1e-10)
    assert edges[0] == 0 and np.all(np.diff(edges) > 0)          # the rows cover every sample once
    full = prob.full_outputs(b, a, [0.3], np.arange(1.0, len(steps) + 1))[0]
    np.testing.assert_allclose(full, 0.3 + lfilter(b, a, np.arange(1.0, len(steps) + 1) @ w), atol=1e-10)


def test_too_low_order_is_a_misfit_warning_and_the_noise_comes_from_the_baseline():
    # a resonance (zeta 0.3 at 1500 rad/s) and a real pole fitted with the default 2/2: fit 97.5 %, a residual
    # 12 times the 20 nm noise; it used to be reported as 230 nm of sensor noise (and validate simulated that)
    # with only a hint to *lower* the order
    wn, zeta = 1500.0, 0.3
    pair = [complex(-zeta * wn, s * wn * np.sqrt(1 - zeta**2)) for s in (1, -1)]
    dyn = Dynamics([], pair + [-300.0])
    u, y = simulate_steps(dyn, [10.0], segment=900, seed=4)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always", PiezoIdentWarning)
        f = StepFit(2, 2).fit((u, y, TS))
    texts = [str(w.message) for w in rec]
    assert any("does not describe the step" in t and "--poles 3" in t for t in texts), texts
    assert not any("fewer zeros/poles" in t or "lower order" in t for t in texts), texts
    assert f.misfit_ is not None and f.section()["misfit"] == f.misfit_
    assert f.noise_std_um_ == pytest.approx(0.02, rel=0.25)  # the baseline's 100 samples: ~7 % std
    with warnings.catch_warnings():
        warnings.simplefilter("error", PiezoIdentWarning)
        good = StepFit(0, 3).fit((u, y, TS))
    assert good.misfit_ is None and "misfit" not in good.section()
    assert good.noise_std_um_ == pytest.approx(0.02, rel=0.1)
    assert_roots_close(good.dynamics_.poles, good.poles_std_, dyn.poles)


@pytest.mark.parametrize("seed", [1, 8])
def test_default_orders_of_a_first_order_device_are_one_pole(seed):
    # a first-order device (pole -250 rad/s), one 10 V step: for 2 of 12 noise seeds a 2/2 fit puts the
    # second pole at -28 000 to -34 000 rad/s, beyond what 0.2 ms resolves: the orders the user asks for
    # stay an error, the default search picks one pole (no warning: nothing was asked that failed)
    from _first_order_step import TRUTH as truth, first_order_step

    u, y = first_order_step(seed)
    with pytest.raises(FitError, match="faster than the sample time"):
        fit_step_dynamics((u, y, TS), n_zeros=2, n_poles=2)   # orders the user asked for: still an error
    res = fit_step_dynamics((u, y, TS))
    assert res.section["orders"] == {"zeros": 0, "poles": 1}
    assert res.section["order_selection"]["chosen"] == [0, 1]
    assert_roots_close(res.fitter.dynamics_.poles, res.fitter.poles_std_, truth.poles, rel_tol=0.01)


def test_a_third_pole_is_found_not_replaced_by_zeros():
    # poles -2500, -1200, -200 rad/s: 2/2 fits to the noise with complex right-half-plane zeros
    # (+2163 +/- 3196j in the audit run), which the full IMC design keeps as an all-pass, asking 26 V, not 10 V.
    # The default search prefers the three poles (fewer parameters at a BIC within the tie of 2/2's)
    dyn = Dynamics([], [-2500.0, -1200.0, -200.0])
    u, y = simulate_steps(dyn, [10.0], segment=900, seed=2)
    res = fit_step_dynamics((u, y, TS))
    assert res.section["orders"] == {"zeros": 0, "poles": 3}
    table = res.section["order_selection"]["candidates"]
    assert {(c["zeros"], c["poles"]) for c in table} >= {(0, 3), (1, 2), (2, 2)}
    assert np.all(res.fitter.dynamics_.poles.real < 0) and res.fitter.dynamics_.zeros.size == 0
    assert np.min(np.abs(res.fitter.dynamics_.poles)) == pytest.approx(200.0, rel=0.02)


def test_the_order_search_of_a_long_step_train_looks_at_its_first_samples(monkeypatch):
    """On a long record the candidates are fitted on its first steps; the chosen order then on everything."""
    import piezo_ident.identify.dynamics.orders as orders
    from piezo_ident.identify.dynamics.records import as_step_records, first_samples

    dyn = Dynamics([], [-2500.0, -1200.0, -200.0])
    u, y = simulate_steps(dyn, [10.0, 0.0, 10.0, 0.0, 10.0, 0.0], segment=900, seed=2)
    monkeypatch.setattr(orders, "ORDER_SEARCH_SAMPLES", 2000)       # the first two steps of six
    seen = []
    real_fit = StepFit.fit

    def spy(self, data, sample_time_s=None, **kw):
        out = real_fit(self, data, sample_time_s, **kw)
        seen.append((self.n_zeros, self.n_poles, self.metrics_.n_samples))
        return out

    monkeypatch.setattr(StepFit, "fit", spy)
    res = fit_step_dynamics((u, y, TS))
    assert res.section["orders"] == {"zeros": 0, "poles": 3}
    assert {s[2] for s in seen[:-1]} == {2000}                       # every candidate on the first 2000
    assert seen[-1] == (0, 3, u.size)                                # the chosen order: every sample
    assert res.section["order_selection"]["searched_samples"] == 2000
    assert res.fitter.metrics_.n_samples == u.size
    # a short record is searched whole
    recs = as_step_records((u, y, TS))
    assert first_samples(recs, u.size) is None
    cut = first_samples(recs + recs, u.size + 10)
    assert [r.input_v.size for r in cut] == [u.size, 10]


def test_a_refinement_stopped_at_its_budget_is_said_not_hidden():
    # issue 11: least_squares status 0 (max_nfev reached) was accepted silently.  The parametrisation keeps
    # D(0) = 1 and stability, so the result is a valid D(s), but not the best fit: the user is told, and so is
    # the model file
    d = paper_dynamics()["y"]
    u, y = simulate_steps(d, [10.0], segment=900, seed=1)
    with pytest.warns(PiezoIdentWarning, match=r"stopped at its budget of 3 evaluations .* before converging"):
        f = StepFit(max_nfev=3).fit((u, y, TS))
    assert f.not_converged_ is not None and f.section()["not_converged"] == f.not_converged_
    assert "max_nfev=6" in f.not_converged_ and "fewer zeros/poles" in f.not_converged_
    with warnings.catch_warnings():
        warnings.simplefilter("error", PiezoIdentWarning)        # the default budget converges here: no warning
        g = StepFit().fit((u, y, TS))
    assert g.not_converged_ is None and "not_converged" not in g.section()
    assert_roots_close(g.dynamics_.poles, g.poles_std_, d.poles)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_lightly_damped_mode_from_one_step_with_default_options(seed):
    """Issue 12's acceptance: a 300 Hz mode (zeta 0.04) and a 15 Hz real pole, one 5 V step at 10 kHz, 10 nm noise.

    The default orders come out 0/3 with the mode within 1 % (measured: 0.01 %); the old default 2/2 replaced the
    mode with a spurious right-half-plane zero (fit ~96 %), and its BIC says so."""
    from _dyn_plants import TS as ts, mode_and_slow_pole, record

    truth = mode_and_slow_pole()
    u = np.where(np.arange(3000) >= 200, 5.0, 0.0)
    u, y = record(truth, 2.0, 0, u, 0.01, seed, ts=ts)
    res = fit_step_dynamics((u, y, ts))
    assert res.section["orders"] == {"zeros": 0, "poles": 3} and res.fitter.delay_s_ == 0.0
    pair = [p for p in res.fitter.dynamics_.poles if p.imag > 0][0]
    true_pair = [p for p in truth.poles if p.imag > 0][0]
    assert abs(pair) == pytest.approx(abs(true_pair), rel=0.01)
    assert -pair.real / abs(pair) == pytest.approx(0.04, rel=0.1)
    with pytest.warns(PiezoIdentWarning, match="does not describe the step"):
        old = fit_step_dynamics((u, y, ts), n_zeros=2, n_poles=2, delay="none")
    assert np.any(old.fitter.dynamics_.zeros.real > 0) and not np.any(old.fitter.dynamics_.poles.imag != 0)
    assert old.fitter.bic() > res.fitter.bic() + 100
    table = res.section["order_selection"]["candidates"]
    assert any(c["zeros"] == 2 and c["poles"] == 2 for c in table)           # it was tried and lost
