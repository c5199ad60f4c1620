"""The shared parts of the dynamics fits: the parametrisation of D(s), exact ZOH sampling with a fractional
delay (checked against an independent fine-step simulation), the optimiser and the order choice."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lsim

from piezo_ident.identify.dynamics import sample_dynamics
from piezo_ident.identify.dynamics.order_search import Candidate, choose_candidate, order_grid
from piezo_ident.identify.dynamics.rational import RationalForm, levenberg_marquardt
from piezo_ident.models.dynamics import Dynamics, paper_dynamics

roots_st = st.tuples(
    st.floats(50.0, 20_000.0), st.floats(0.01, 0.9),            # a mode: frequency (rad/s) and damping
    st.floats(20.0, 30_000.0),                                   # a real pole
    st.floats(500.0, 50_000.0), st.sampled_from([-1.0, 1.0]),    # a real zero, either half-plane
)


def _dyn(wn, zeta, p, z, sign):
    pair = complex(-zeta * wn, wn * np.sqrt(1 - zeta**2))
    return Dynamics(zeros=[sign * z], poles=[pair, pair.conjugate(), -p])


@settings(max_examples=40, deadline=None)
@given(roots_st, st.sampled_from([1e-4, 2e-4]))
def test_sampling_without_delay_is_the_sensor_model_of_dynamics(r, ts):
    d = _dyn(*r)
    b, a = sample_dynamics(d, ts)
    b0, a0 = d.sensor_tf(ts)
    assert b[0] == 0.0
    np.testing.assert_allclose(a, a0, atol=1e-12)
    np.testing.assert_allclose(b, b0, atol=1e-12 * max(1.0, np.max(np.abs(b0))))


@settings(max_examples=20, deadline=None)
@given(roots_st, st.integers(1, 6))
def test_a_whole_sample_delay_shifts_the_numerator(r, m):
    d = _dyn(*r)
    b, a = sample_dynamics(d, 1e-4, m * 1e-4)
    b0, a0 = d.sensor_tf(1e-4)
    np.testing.assert_allclose(b, np.concatenate([np.zeros(m), b0]), atol=1e-12 * max(1.0, np.max(np.abs(b0))))


@pytest.mark.parametrize("dyn", [Dynamics(zeros=[], poles=[-300 + 2500j, -300 - 2500j, -800]),
                                 Dynamics(zeros=[4000.0], poles=[-150 + 6000j, -150 - 6000j, -2000])])
@pytest.mark.parametrize("delay_samples", [0.3, 2.65])
def test_fractional_delay_matches_a_fine_step_simulation(dyn, delay_samples):
    """The ZOH input delayed by a fraction of a sample, simulated 40x finer with lsim, read at the samples."""
    ts, fine = 1e-4, 40
    rng = np.random.default_rng(0)
    u = rng.standard_normal(400)
    shift = int(round(delay_samples * fine))
    u_fine = np.concatenate([np.zeros(shift), np.repeat(u, fine)])[: u.size * fine]
    t_fine = np.arange(u_fine.size) * ts / fine
    _, y_fine, _ = lsim((dyn.num, dyn.den), u_fine, t_fine, interp=False)      # exact ZOH on the fine grid
    y_ref = y_fine[::fine]                        # strictly proper: y(kT-) = y(kT)
    b, a = sample_dynamics(dyn, ts, delay_samples * ts)
    from scipy.signal import lfilter

    y = lfilter(b, a, u)
    # the delay is a whole number of fine steps, so both are exact: equal to rounding
    assert np.max(np.abs(y - y_ref)) <= 1e-8 * np.max(np.abs(y_ref))


def test_biproper_sensor_convention_holds_with_a_fractional_delay():
    """The paper's biproper D_y with 0.5 sample of delay: the sensor reads the left limit y(kT-) (fine-step lsim)."""
    d = paper_dynamics()["y"]
    ts, fine = 2e-4, 40
    rng = np.random.default_rng(1)
    u = rng.standard_normal(300)
    u_fine = np.concatenate([np.zeros(fine // 2), np.repeat(u, fine)])[: u.size * fine]
    _, y_fine, _ = lsim((d.num, d.den), u_fine, np.arange(u_fine.size) * ts / fine, interp=False)
    y_ref = np.r_[0.0, y_fine[fine - 1:: fine][: u.size - 1]]          # one fine step before each sample
    b, a = sample_dynamics(d, ts, 0.5 * ts)
    from scipy.signal import lfilter

    y = lfilter(b, a, u)
    assert b[0] == 0.0
    assert np.max(np.abs(y - y_ref)) <= 0.03 * np.max(np.abs(y_ref))   # one fine step of a 7461 rad/s zero: ~1 %


@settings(max_examples=30, deadline=None)
@given(roots_st)
def test_roots_round_trip_and_unit_dc_gain(r):
    d = _dyn(*r)
    form, theta = RationalForm.from_roots(d.zeros, d.poles, 1000.0)
    z, p = form.roots(theta)
    # matched root by root: sorting puts -20 before -20 + 2000j or after it by a rounding of the real part
    for got, want in ((z, d.zeros), (p, d.poles)):
        assert got.size == want.size
        for w in want:
            assert np.min(np.abs(got - w)) <= 1e-9 * abs(w), (got, want)
    logd, _ = form.log_response(theta, np.array([0.0, 1j * 500.0, 1j * 5000.0]))
    assert abs(logd[0]) < 1e-12                                     # D(0) = 1
    np.testing.assert_allclose(np.exp(logd[1:]), d(np.array([500j, 5000j])), rtol=1e-9)
    s0 = np.array([1j * 700.0])
    _, jac = form.log_response(theta, s0)
    for i in range(theta.size):
        tp = theta.copy()
        tp[i] += 1e-7
        fd = (form.log_response(tp, s0)[0] - form.log_response(theta, s0)[0]) / 1e-7
        np.testing.assert_allclose(jac[0, i], fd[0], rtol=1e-4, atol=1e-6)


def test_state_space_realisation_is_d_of_s():
    d = Dynamics(zeros=[-3000 + 8000j, -3000 - 8000j, 500.0], poles=[-100, -200 + 2500j, -200 - 2500j, -9000, -15000])
    form, theta = RationalForm.from_roots(d.zeros, d.poles, 2000.0)
    a, b, c, dd = form.state_space(theta)
    for w in (0.0, 300.0, 3000.0, 30000.0):
        g = c @ np.linalg.solve(1j * w * np.eye(a.shape[0]) - a, b) + dd
        assert np.isclose(g, d(1j * w), rtol=1e-9)


def test_levenberg_marquardt_converges_and_says_so():
    t = np.linspace(0, 1, 50)
    y = 2.0 * np.exp(-3.0 * t)
    res = levenberg_marquardt(lambda x: x[0] * np.exp(-x[1] * t) - y,
                              lambda x, r: np.column_stack([np.exp(-x[1] * t), -x[0] * t * np.exp(-x[1] * t)]),
                              [1.0, 1.0])
    assert res.converged and np.allclose(res.x, [2.0, 3.0], atol=1e-6)
    stopped = levenberg_marquardt(lambda x: x[0] * np.exp(-x[1] * t) - y,
                                  lambda x, r: np.column_stack([np.exp(-x[1] * t), -x[0] * t * np.exp(-x[1] * t)]),
                                  [1.0, 1.0], max_iter=1)
    assert not stopped.converged and "1 iterations" in stopped.message


def test_order_grid_and_the_tie_rule():
    assert order_grid(3)[:5] == [(0, 1), (0, 2), (1, 1), (0, 3), (1, 2)]
    assert order_grid(4, n_zeros=0) == [(0, 1), (0, 2), (0, 3), (0, 4)]
    # a mode (0 zeros, 4 poles) and spurious zeros (2, 2) tie: the mode wins; a clearly better BIC wins anyway
    tie = [Candidate(2, 2, 6, bic=-100.0), Candidate(0, 4, 6, bic=-99.0)]
    assert (choose_candidate(tie).n_zeros, choose_candidate(tie).n_poles) == (0, 4)
    clear = [Candidate(2, 2, 6, bic=-110.0), Candidate(0, 4, 6, bic=-99.0)]
    assert choose_candidate(clear).n_zeros == 2
    fewer = [Candidate(0, 3, 5, bic=-99.5), Candidate(0, 5, 7, bic=-100.0)]
    assert choose_candidate(fewer).n_poles == 3
