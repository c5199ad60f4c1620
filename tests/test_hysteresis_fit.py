"""PIFit: recovery of known simulated plants, exact inverse, compensation, real data, bad input.

Records are small (a 1 Hz sine at 5 kHz over 2 s): the hysteresis is rate independent,
so this is the paper's 0.1 Hz experiment in a tenth of the samples.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter, lfilter_zi

from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.errors import FitError, InputError, ModelError, NotFittedError, PiezoIdentWarning
from piezo_ident.models.hysteresis import PIModel
import piezo_ident.identify.hysteresis.radii as radii_module
from piezo_ident.identify.hysteresis import (AUTO_OPERATOR_CANDIDATES, PIFit, constrained_weights, fit_hysteresis,
                                             load_hysteresis)
from piezo_ident.identify.hysteresis.bank import initial_state, regressors, sensor_filter
from piezo_ident.identify.hysteresis.radii import search_radii
from piezo_ident.models.play import play_bank
from piezo_ident.simulate.plant import paper_cantilever

TS = 2e-4            # 5 kHz
NOISE = 0.02         # µm, the paper's sensor
T = np.arange(int(round(2.0 / TS))) * TS


def sine(amp_v: float, freq_hz: float = 1.0) -> np.ndarray:
    return amp_v * np.sin(2 * np.pi * freq_hz * T)


def measure(h: PIModel, u: np.ndarray, rng: np.random.Generator | None, dynamics: Dynamics | None = None,
            noise_um: float = NOISE) -> np.ndarray:
    """Truth output (independent of the fitter's code): PI model, then D at rest, then noise."""
    y = h.output(u)
    if dynamics is not None:
        b, a = dynamics.sensor_tf(TS)
        rest = h.offset + float(h.weights @ h.initial_state)
        y = lfilter(b, a, y, zi=lfilter_zi(b, a) * rest)[0]
    if rng is not None:
        y = y + rng.normal(0.0, noise_um, y.size)
    return y


PAPER_Y = paper_cantilever().direct("y").hysteresis   # 7 operators, radii 0 .. 7.3 V


def _mode(freq_hz: float, zeta: float) -> complex:
    w = 2 * np.pi * freq_hz
    return complex(-zeta * w, w * np.sqrt(1 - zeta ** 2))


# higher-order D(s) (issue #12): a lightly damped mode (zeta 0.02 at 600 Hz) beside the paper's two poles,
# and a second, damped mode; the fit used to refuse anything beyond 3 poles
LIGHT = _mode(600.0, 0.02)
D4 = Dynamics(zeros=[-7461.0], poles=[-172.0, -2333.0, LIGHT, LIGHT.conjugate()])
D6 = Dynamics(zeros=[-7461.0, 3601.0], poles=[-172.0, -2333.0, LIGHT, LIGHT.conjugate(), _mode(1500.0, 0.3),
                                              _mode(1500.0, 0.3).conjugate()])


def quiet_fit(fitter: PIFit, u, y, ts=TS) -> PIFit:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return fitter.fit(u, y, ts)


# --------------------------------------------------------------------------- kernel

def test_fit_kernel_matches_play_bank_and_lfilter():
    rng = np.random.default_rng(3)
    u = np.cumsum(rng.normal(0, 0.3, 3000))
    radii = np.array([0.0, 0.4, 1.1, 2.5])
    u_prev = float(u[0]) + 0.7
    z0, _, _ = initial_state(float(u[0]), radii, u_prev)
    rows = np.arange(0, 3000, 7, dtype=np.int64)
    for dyn in (None, paper_dynamics()["y"], paper_dynamics()["z"], D4, D6):
        phi, d_r, d_q = regressors(u, radii, u_prev, sensor_filter(dyn, TS), rows, derivatives=True)
        assert np.array_equal(phi, regressors(u, radii, u_prev, sensor_filter(dyn, TS), rows))
        ref = play_bank(u, radii, z0)
        if dyn is not None:
            b, a = dyn.sensor_tf(TS)
            ref = np.column_stack([lfilter(b, a, ref[:, i], zi=lfilter_zi(b, a) * z0[i])[0] for i in range(4)])
        np.testing.assert_allclose(phi, ref[rows], rtol=0, atol=1e-11)
        # derivative wrt the radii against central differences (away from switching instants)
        h = 1e-7
        for i in range(1, 4):
            rp, rm = radii.copy(), radii.copy()
            rp[i] += h
            rm[i] -= h
            fd = []
            for rr in (rp, rm):
                zz, _, _ = initial_state(float(u[0]), rr, u_prev)
                out = play_bank(u, rr, zz)[:, i]
                if dyn is not None:
                    out = lfilter(b, a, out, zi=lfilter_zi(b, a) * zz[i])[0]
                fd.append(out[rows])
            np.testing.assert_allclose(d_r[:, i], (fd[0] - fd[1]) / (2 * h), atol=1e-5)


# --------------------------------------------------------------------------- recovery of known truth

def test_recovers_radii_off_the_starting_grid():
    # the 5-operator starting grid is 0, 2, 4, 6, 8 V: none of the true radii is on it
    truth = PIModel(radii=[0.0, 0.53, 1.71, 3.37, 6.13], weights=[2.0, 0.45, 0.3, 0.2, 0.12])
    rng = np.random.default_rng(11)
    u = sine(10.0)
    f = quiet_fit(PIFit(n_operators=5, delay=0), u, measure(truth, u, rng))
    np.testing.assert_allclose(f.model_.radii, truth.radii, atol=0.03)       # V
    np.testing.assert_allclose(f.model_.weights, truth.weights, rtol=0.03)
    assert f.metrics_.rms_error_um < 1.1 * NOISE
    u5 = sine(5.0)
    assert np.sqrt(np.mean((f.model_.output(u5) - truth.output(u5)) ** 2)) < 0.25 * NOISE


@pytest.mark.parametrize("n_fit", [4, 15])
def test_different_operator_count_than_the_truth(n_fit):
    rng = np.random.default_rng(12)
    u = sine(10.0)
    f = quiet_fit(PIFit(n_operators=n_fit), u, measure(PAPER_Y, u, rng))
    assert f.model_.n_operators == n_fit
    # against the noiseless truth on held-out inputs (5 V and a two-tone 8 V signal)
    rng_out = np.ptp(PAPER_Y.output(u))
    for u_val in (sine(5.0), 6.0 * np.sin(2 * np.pi * T) + 2.0 * np.sin(2 * np.pi * 3.0 * T)):
        err = f.model_.output(u_val) - PAPER_Y.output(u_val)
        bound = 0.005 if n_fit == 15 else 0.01      # fraction of the 10 V range
        assert np.max(np.abs(err)) < bound * rng_out
    assert f.model_.is_invertible()


def test_dynamics_accounted_gives_noise_level_held_out_error():
    plant = paper_cantilever(TS)
    dyn = plant.direct("y").dynamics
    rng = np.random.default_rng(13)
    u, u5 = sine(10.0), sine(5.0)
    y, y5 = measure(PAPER_Y, u, rng, dyn), measure(PAPER_Y, u5, rng, dyn)
    with_d = quiet_fit(PIFit(dynamics=dyn), u, y)
    val = with_d.evaluate(u5, y5)
    assert with_d.metrics_.dynamics_accounted and val.dynamics_accounted
    assert val.rms_error_um < 2 * NOISE
    assert with_d.delay_samples_ <= 1
    # the same fit ignoring D (and no delay to absorb its lag) misses by far more than the noise
    without = quiet_fit(PIFit(delay=0), u, y)
    assert not without.metrics_.dynamics_accounted
    assert without.evaluate(u5, y5).rms_error_um > 3 * NOISE


@pytest.mark.parametrize("dyn", [D4, D6], ids=["4 poles", "6 poles"])
def test_higher_order_dynamics_are_accounted_for(dyn):
    """A D(s) of any order (here with a mode at zeta 0.02) passes through the fit; the truth is recovered."""
    rng = np.random.default_rng(22)
    u, u5 = sine(10.0), sine(5.0)
    y, y5 = measure(PAPER_Y, u, rng, dyn), measure(PAPER_Y, u5, rng, dyn)
    f = quiet_fit(PIFit(n_operators=7, dynamics=dyn), u, y)
    assert f.metrics_.dynamics_accounted and f.delay_samples_ == 0
    assert f.metrics_.rms_error_um < 1.1 * NOISE
    np.testing.assert_allclose(f.model_.radii, PAPER_Y.radii, atol=0.05)     # V
    assert f.evaluate(u5, y5).rms_error_um < 1.2 * NOISE
    # the hysteresis itself, against the noiseless truth on held-out inputs: within a tenth of the noise
    # (the fit's own noise uncertainty is about NOISE * sqrt(8 / 10000) = 0.6 nm)
    for u_val in (u5, 6.0 * np.sin(2 * np.pi * T) + 2.0 * np.sin(2 * np.pi * 3.0 * T)):
        err = f.model_.at_rest(0.0).output(u_val) - PAPER_Y.at_rest(0.0).output(u_val)
        assert np.sqrt(np.mean(err ** 2)) < 0.1 * NOISE
    # ignoring D (and with no delay to absorb its lag) misses by far more than the noise
    assert quiet_fit(PIFit(n_operators=7, delay=0), u, y).evaluate(u5, y5).rms_error_um > 3 * NOISE


def test_delay_is_estimated():
    truth = PIModel(radii=PAPER_Y.radii, weights=PAPER_Y.weights, delay_samples=7)
    u = sine(10.0)
    f = quiet_fit(PIFit(n_operators=7), u, measure(truth, u, np.random.default_rng(14)))
    assert f.delay_samples_ == 7 and f.model_.delay_samples == 7


def test_initial_state_is_estimated_or_excluded():
    # the actuator came down from +10 V before the record: every operator sits at u_0 + r
    z0 = np.clip(10.0, -PAPER_Y.radii, PAPER_Y.radii)
    truth = PIModel(radii=PAPER_Y.radii, weights=PAPER_Y.weights, initial_state=z0)
    u = sine(10.0)
    y = measure(truth, u, np.random.default_rng(15))
    est = quiet_fit(PIFit(n_operators=7, delay=0), u, y)
    assert est.result_.initial_state_method == "estimated"
    # every operator starts at u_0 + r (the truth's state, with the fitted radii)
    np.testing.assert_allclose(est.model_.initial_state, est.model_.radii, atol=1e-9)
    np.testing.assert_allclose(est.model_.radii, PAPER_Y.radii, atol=0.1)
    assert est.metrics_.rms_error_um < 1.1 * NOISE
    # assuming the centred state instead is visibly wrong over the first quarter period ...
    centred = PIModel(radii=est.model_.radii, weights=est.model_.weights, offset=est.model_.offset)
    assert np.max(np.abs(centred.output(u) - y)[:2500]) > 10 * NOISE
    # excluding a start-up keeps those samples out of the fit and its metrics
    exc = quiet_fit(PIFit(n_operators=7, delay=0, start_s=0.5), u, y)
    assert exc.result_.initial_state_method == "estimated, start-up before 0.5 s excluded"
    assert exc.metrics_.first_sample == 2500 and exc.metrics_.rms_error_um < 1.1 * NOISE


def test_auto_operator_count_uses_held_out_error():
    truth = PIModel(radii=[0.0, 1.3, 3.9, 6.4], weights=[2.1, 0.5, 0.3, 0.2])
    u = sine(10.0)
    f = quiet_fit(PIFit(n_operators="auto", delay=0), u, measure(truth, u, np.random.default_rng(16)))
    table = f.operator_table_
    assert [r["n_operators"] for r in table] == list(AUTO_OPERATOR_CANDIDATES)
    assert sum(r["chosen"] for r in table) == 1
    chosen = next(r for r in table if r["chosen"])
    assert chosen["n_operators"] == f.model_.n_operators >= 4
    best = min(r["heldout_rms_pct"] for r in table)
    assert chosen["heldout_rms_pct"] <= 1.02 * best
    # too few operators is worse on held-out data than the chosen count
    assert table[0]["heldout_rms_pct"] > 2 * chosen["heldout_rms_pct"]


def test_coupling_path_weights_free_in_sign():
    # a decreasing cross path (U_y -> z), never inverted
    truth = PIModel(radii=[0.0, 1.2, 3.5], weights=[-0.045, 0.012, -0.008], offset=0.1)
    u = sine(10.0)
    y = measure(truth, u, np.random.default_rng(17), noise_um=0.005)
    f = quiet_fit(PIFit(n_operators=3, delay=0, invertible=False), u, y)
    np.testing.assert_allclose(f.model_.weights, truth.weights, atol=2e-3)
    assert f.metrics_.rms_error_um < 1.2 * 0.005
    # fitted as an invertible, falling characteristic (it used to be refused), with the same accuracy
    with pytest.warns(PiezoIdentWarning, match="falls as the input rises"):
        g = PIFit(n_operators=3, delay=0, invertible=True, voltage_limits_v=(-10, 10)).fit(u, y, TS)
    np.testing.assert_allclose(g.model_.weights, truth.weights, atol=2e-3)
    assert g.metrics_.rms_error_um < 1.2 * 0.005
    assert g.model_.is_decreasing() and g.model_.is_invertible()


def test_constrained_weights_equal_least_squares_when_inactive_and_hold_when_active():
    rng = np.random.default_rng(18)
    u = sine(10.0)[::10]
    phi = play_bank(u, [0.0, 2.0, 4.0, 6.0])
    y = phi @ [2.0, 0.3, 0.2, 0.1] + 0.5 + rng.normal(0, 0.02, u.size)
    w, c, info = constrained_weights(phi, y)
    ls = np.linalg.lstsq(np.column_stack([phi, np.ones(u.size)]), y, rcond=None)[0]
    assert info["status"] == "optimal" and info["attempt"] == 0      # no constraint binds: no solver run
    np.testing.assert_allclose(np.append(w, c), ls, rtol=1e-5, atol=1e-6)
    # OSQP on the same problem lands on the same point (to its tolerance, 1e-9 relative on the whitened problem)
    w_s, c_s, info_s = constrained_weights(phi, y, always_solve=True)
    assert info_s["solver"] == "OSQP" and info_s["status"] == "optimal"
    np.testing.assert_allclose(np.append(w_s, c_s), np.append(w, c), rtol=1e-7, atol=1e-9 * np.max(np.abs(w)))
    # data that want a negative second weight: monotone forces it to 0, partial sums stay >= eps
    y2 = phi @ [2.0, -0.3, 0.2, 0.1] + rng.normal(0, 0.02, u.size)
    w2, _, info2 = constrained_weights(phi, y2, monotone=True)
    assert np.all(w2[1:] >= -1e-9) and w2[1] < 1e-6
    y3 = phi @ [1.0, -1.5, 0.2, 0.1]           # falls after the first operator: not invertible
    w3, _, info3 = constrained_weights(phi, y3)
    assert info3["solver"] == "OSQP" and info3["attempt"] >= 1
    assert np.all(np.cumsum(w3) >= info3["eps"] * (1 - 1e-6))
    assert PIModel(radii=[0.0, 2.0, 4.0, 6.0], weights=w3).is_invertible()


# --------------------------------------------------------------------------- the inverse

def _full_loop_reference(model: PIModel, kind: int) -> np.ndarray:
    """A reference over the output range of a ±10 V loop (sine, or with inner minor loops)."""
    lo, hi = model.output(np.array([0.0, 10.0, -10.0]))[1:][::-1]
    k = np.linspace(0, 2, 4001)
    shape = np.sin(2 * np.pi * k) if kind == 0 else 0.8 * np.sin(2 * np.pi * k) + 0.2 * np.sin(2 * np.pi * 7 * k)
    return 0.5 * (lo + hi) + 0.5 * (hi - lo) * shape


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 20), data=st.data(), kind=st.integers(0, 1))
def test_inverse_of_random_invertible_models_is_exact(n, data, kind):
    gaps = data.draw(st.lists(st.floats(0.05, 1.5), min_size=n - 1, max_size=n - 1))
    radii = np.concatenate([[0.0], np.cumsum(gaps)])
    w1 = data.draw(st.floats(0.2, 5.0))
    rest = data.draw(st.lists(st.floats(-1.0, 1.0), min_size=n - 1, max_size=n - 1))
    weights = np.concatenate([[w1], rest])
    sums = np.cumsum(weights)
    if np.any(sums <= 0.05 * w1):                 # keep every partial sum clearly positive
        weights[1:] = np.abs(weights[1:])
    u0 = data.draw(st.floats(-3.0, 3.0))
    z0 = np.clip(data.draw(st.floats(-10.0, 10.0)), u0 - radii, u0 + radii)
    model = PIModel(radii=radii, weights=weights, offset=data.draw(st.floats(-5, 5)), initial_state=z0)
    v = _full_loop_reference(model, kind)
    v = np.concatenate([[model.output(np.array([u0]))[0]], v])   # start where the model's state is
    back = model.output(model.inverse().output(v), apply_delay=False)
    assert np.max(np.abs(back - v)) < 1e-9 * np.ptp(v)


def test_inverse_of_fitted_model_and_compensation_against_the_truth():
    u = sine(10.0)
    f = quiet_fit(PIFit(), u, measure(PAPER_Y, u, np.random.default_rng(19)))
    fitted = f.model_
    inv = fitted.inverse()
    for kind in (0, 1):
        v = _full_loop_reference(fitted, kind)
        v = np.concatenate([[fitted.output(np.array([0.0]))[0]], v])
        assert np.max(np.abs(fitted.output(inv.output(v), apply_delay=False) - v)) < 1e-9 * np.ptp(v)
    # compensation of the true actuator: reference over its ±10 V range
    true_lo, true_hi = PAPER_Y.output(np.array([0.0, 10.0, -10.0]))[1:][::-1]
    k = np.linspace(0, 2, 20001)
    ref = 0.5 * (true_lo + true_hi) + 0.5 * (true_hi - true_lo) * np.sin(2 * np.pi * k)
    rng_ref = np.ptp(ref)
    comp = PAPER_Y.output(inv.output(ref))
    uncomp = PAPER_Y.output(ref * 20.0 / rng_ref)       # the plain gain 20 V / range
    comp_max = np.max(np.abs(comp - ref)) / rng_ref
    uncomp_max = np.max(np.abs(uncomp - ref)) / rng_ref
    assert comp_max < 0.01
    assert uncomp_max > 0.03
    print(f"compensated max error {100 * comp_max:.3f} % of range, uncompensated (plain gain) "
          f"{100 * uncomp_max:.2f} %")


# --------------------------------------------------------------------------- real data

def test_real_recording_model_vi_do(REAL_DATA):
    from piezo_ident.io.recording import load_axis_data

    data = load_axis_data(REAL_DATA / "Model_Vi_Do.dat", "y", input_col="1", output_col="5", sample_time_s=0.005)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        f = PIFit(start_s=1.0).fit(data.input_v, data.output_um, data.sample_time_s)
    # the input is 0 .. 3.6 V, much less than the default ±10 V: that is warned about, not refused
    assert any("less than half of the stated range" in str(w.message) for w in caught)
    m = f.metrics_
    assert m.rms_error_pct < 1.0 and m.max_error_pct < 3.0
    assert m.rms_error_pct < 0.5 * m.line_rms_error_pct    # the loop is real: a straight line is far worse
    # the inverse applied to the measured output recovers the applied voltage
    model = f.model_
    u_hat = model.inverse().output(data.output_um)
    d, first = model.delay_samples, m.first_sample
    err = u_hat[first:] - data.input_v[first - d: data.n_samples - d]
    u_rms_pct = 100 * np.sqrt(np.mean(err ** 2)) / np.ptp(data.input_v)
    assert u_rms_pct < 1.0
    print(f"real data: RMS {m.rms_error_pct:.3f} %, max {m.max_error_pct:.3f} % of range "
          f"(line {m.line_rms_error_pct:.2f} / {m.line_max_error_pct:.2f} %), delay {d}, "
          f"inverse recovers the voltage to {u_rms_pct:.3f} % RMS")


# --------------------------------------------------------------------------- size
# Speed is measured by benchmarks/run.py (ratios against C in the same run), not asserted here.

def test_fit_of_a_million_samples_with_dynamics():
    plant = paper_cantilever(TS)
    n = 1_000_000
    t = np.arange(n) * TS
    u = 10.0 * np.sin(2 * np.pi * 0.1 * t)
    y = plant.simulate({"y": u}, np.random.default_rng(20))["y"]
    f = PIFit(dynamics=plant.direct("y").dynamics).fit(u, y, TS)
    assert f.metrics_.n_samples >= n - 200 and f.metrics_.rms_error_um < 1.5 * NOISE


# --------------------------------------------------------------------------- bad input and warnings

def test_not_persistently_exciting_inputs_are_refused():
    ramp = np.linspace(-10, 10, 5000)
    with pytest.raises(InputError, match="never changes direction"):
        PIFit().fit(ramp, PAPER_Y.output(ramp), TS)
    const = np.full(5000, 2.0)
    with pytest.raises(InputError, match="not persistently exciting"):
        PIFit().fit(const, np.linspace(0, 1, 5000), TS)
    with pytest.raises(InputError, match="never changes"):
        PIFit().fit(sine(10.0), np.ones(T.size), TS)


def test_bad_arrays_and_settings():
    u = sine(10.0)
    y = PAPER_Y.output(u)
    with pytest.raises(InputError, match="samples but the output has"):
        PIFit().fit(u, y[:-1], TS)
    with pytest.raises(InputError, match="NaN"):
        PIFit().fit(np.where(T > 1, np.nan, u), y, TS)
    with pytest.raises(InputError, match="sample time"):
        PIFit().fit(u, y, 0.0)
    with pytest.raises(InputError, match="number of operators"):
        PIFit(n_operators=0).fit(u, y, TS)
    with pytest.raises(InputError, match="delay"):
        PIFit(delay=-1).fit(u, y, TS)
    with pytest.raises(InputError, match="start"):
        PIFit(start_s=5.0).fit(u, y, TS)
    with pytest.raises(NotFittedError):
        PIFit().evaluate(u, y)
    assert isinstance(NotFittedError("x"), AttributeError)


def test_model_without_hysteresis_where_one_is_needed():
    doc = {"schema": "piezo-ident/model", "version": 1, "axes": {"y": {"dynamics": {}}}}
    with pytest.raises(ModelError, match="no hysteresis for axis y"):
        load_hysteresis(doc, "y")
    with pytest.raises(ModelError, match="coupling path from y to z"):
        load_hysteresis(doc, "z", coupling_from="y")
    good = {"axes": {"y": {"hysteresis": PAPER_Y.to_dict()}}}
    loaded = load_hysteresis(good, "y")
    np.testing.assert_array_equal(loaded.radii, PAPER_Y.radii)
    np.testing.assert_array_equal(loaded.weights, PAPER_Y.weights)


def test_warnings_small_amplitude_short_record_clipped_output():
    rng = np.random.default_rng(21)
    u = sine(3.0)
    with pytest.warns(PiezoIdentWarning, match="less than half of the stated range"):
        PIFit(n_operators=4).fit(u, measure(PAPER_Y, u, rng), TS)
    u_short = sine(10.0)[:3500]            # 0.7 of a period: up, then down past zero
    with pytest.warns(PiezoIdentWarning, match="less than one full period"):
        PIFit(n_operators=4).fit(u_short, measure(PAPER_Y, u_short, rng), TS)
    y = np.minimum(PAPER_Y.output(sine(10.0)), 25.0)
    with pytest.warns(PiezoIdentWarning, match="clipped"):
        PIFit(n_operators=4).fit(sine(10.0), y, TS)
    # a clean full-range record raises no warning at all
    with warnings.catch_warnings():
        warnings.simplefilter("error", PiezoIdentWarning)
        fit_hysteresis(sine(10.0), measure(PAPER_Y, sine(10.0), rng), TS, n_operators=4)


def test_solver_failure_is_a_fit_error(monkeypatch):
    import cvxpy as cp

    def broken(self, *args, **kwargs):
        raise cp.error.SolverError("simulated OSQP failure")

    monkeypatch.setattr(cp.Problem, "solve", broken)
    phi = play_bank(sine(10.0)[::20], [0.0, 2.0])
    # a falling second branch: the partial-sum constraint binds, so the solver is needed
    with pytest.raises(FitError, match="not solved by OSQP.*attempt 1.*attempt 2"):
        constrained_weights(phi, phi @ [1.0, -1.5])
    with pytest.raises(FitError, match="not solved by OSQP"):
        constrained_weights(phi, phi @ [1.0, 0.2], always_solve=True)


def test_radii_search_that_stops_at_its_budget_is_warned():
    # issue #11: the search's own status used to be dropped after its re-solves
    u = sine(10.0)
    y = measure(PAPER_Y, u, np.random.default_rng(23))
    with pytest.warns(PiezoIdentWarning, match=r"radii stopped at its budget of 1 evaluation before"):
        f = PIFit(n_operators=8, max_iterations=1, swap_passes=0).fit(u, y, TS)
    assert f.result_.solver["radii_search"]["converged"] is False
    with warnings.catch_warnings():
        warnings.simplefilter("error", PiezoIdentWarning)
        g = PIFit(n_operators=8).fit(u, y, TS)
    assert g.result_.solver["radii_search"]["converged"] is True and g.result_.solver["status"] == "optimal"


@pytest.mark.parametrize("n_operators", [7, 15])
def test_output_unit_does_not_change_the_fit(n_operators):
    # issue #11: the same recording with the output in nm (x 1000, no unit stated) let OSQP stop at its
    # iteration limit and cvxpy's "Solution may be inaccurate" reach the user
    dyn = paper_dynamics()["y"]
    u = sine(10.0)
    y = measure(PAPER_Y, u, np.random.default_rng(24), dyn)
    with warnings.catch_warnings():
        warnings.simplefilter("error")            # no warning of anyone's
        um = PIFit(n_operators=n_operators, dynamics=dyn).fit(u, y, TS)
        nm = PIFit(n_operators=n_operators, dynamics=dyn).fit(u, 1000.0 * y, TS)
    assert nm.result_.solver["status"] == "optimal" and nm.delay_samples_ == um.delay_samples_
    assert nm.metrics_.rms_error_um == pytest.approx(1000.0 * um.metrics_.rms_error_um, rel=1e-4)
    # the x 1000 model: with as many operators as the truth the same numbers to rounding; with 15 the
    # radii search (stopping within 1 % of a noise variance) may end elsewhere along a flat valley,
    # which moves the output by far less than the noise
    bound = 1e-9 if n_operators == 7 else 0.02 * NOISE
    assert np.max(np.abs(nm.model_.output(u) / 1000.0 - um.model_.output(u))) < bound
    np.testing.assert_allclose(nm.model_.weights / 1000.0, um.model_.weights,
                               rtol=0, atol=1e-9 if n_operators == 7 else 0.01 * np.max(um.model_.weights))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow],
          phases=[Phase.explicit, Phase.reuse, Phase.generate])      # no shrinking: each example is a fit
@given(data=st.data())
def test_fitted_models_of_random_plants_invert_exactly(data):
    n_true = data.draw(st.integers(2, 6))
    radii = np.concatenate([[0.0], np.cumsum(data.draw(st.lists(st.floats(0.3, 2.5), min_size=n_true - 1,
                                                                 max_size=n_true - 1)))])
    weights = np.concatenate([[data.draw(st.floats(0.5, 3.0))],
                              data.draw(st.lists(st.floats(0.0, 0.5), min_size=n_true - 1, max_size=n_true - 1))])
    truth = PIModel(radii=radii, weights=weights, offset=data.draw(st.floats(-5, 5)))
    u = sine(10.0)[::5]                           # 1 kHz: rate independent, and quicker
    y = measure(truth, u, np.random.default_rng(data.draw(st.integers(0, 2 ** 31))))
    # at least as many operators as the truth: the fit must reach the noise level
    f = quiet_fit(PIFit(n_operators=data.draw(st.integers(n_true, 10))), u, y, 5 * TS)
    assert f.metrics_.rms_error_um < 1.3 * NOISE
    fitted = f.model_
    v = _full_loop_reference(fitted, data.draw(st.integers(0, 1)))
    v = np.concatenate([[fitted.output(np.array([0.0]), apply_delay=False)[0]], v])
    back = fitted.output(fitted.inverse().output(v), apply_delay=False)
    assert np.max(np.abs(back - v)) < 1e-9 * np.ptp(v)


def test_operator_candidates_share_the_delay_and_state_scans(monkeypatch):
    """Candidates with the same scanning grid reuse its delay and u_prev scan, with unchanged results."""
    rng = np.random.default_rng(11)
    u = sine(10.0)[::4]
    y = measure(PAPER_Y, sine(10.0), rng)[::4]
    ts = 4 * TS
    filt = sensor_filter(None, ts)
    scans: dict = {}
    for n in (2, 4):
        s1, s2 = search_radii(u, y, 0, filt, n, 10, scans=scans), search_radii(u, y, 0, filt, n, 10)
        assert np.array_equal(s1.radii, s2.radii) and (s1.u_prev, s1.delay_samples) == (s2.u_prev, s2.delay_samples)
    assert len(scans) == 1          # n = 2 and n = 4 scan with the same 40-operator grid
    calls = []
    original = radii_module.scan_delay
    monkeypatch.setattr(radii_module, "scan_delay", lambda *a: calls.append(a[2].size) or original(*a))
    quiet_fit(PIFit(n_operators="auto"), u, y, ts)
    grids = {max(4 * n, 40) for n in AUTO_OPERATOR_CANDIDATES}
    assert len(calls) == len(grids) + 1     # one scan per distinct grid, and the final fit's
