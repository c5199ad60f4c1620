"""The step fit's least squares on n + 1 rows (identify/dynamics/compressed.py) against the full problem.

The compressed problem must carry everything MINPACK's Levenberg-Marquardt uses: ``‖r‖``, ``JᵀJ`` and
``Jᵀr`` (to rounding: 1e-10 relative to their scale), and the refinement from it must land where
``scipy.optimize.least_squares`` lands on all the fitted rows (1e-3 standard deviations of each
parameter: far below anything a user could see, far above rounding).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from piezo_ident.identify.dynamics.compressed import CompressedProblem, householder_r, r_factor
from piezo_ident.identify.dynamics.layout import Layout
from piezo_ident.identify.dynamics.records import StepRecord
from piezo_ident.identify.dynamics.rows import Problem, resolved_for, rough_tau_samples
from piezo_ident.identify.dynamics.starts import least_squares_small, ranked_starts
from piezo_ident.identify.dynamics.uncertainty import parameter_covariance
from piezo_ident.models.dynamics import Dynamics

TS = 2e-4


@settings(max_examples=40, deadline=None)
@given(m=st.integers(20, 3000), k=st.integers(1, 25), spread=st.floats(0.0, 6.0), seed=st.integers(0, 2**31 - 1))
def test_compiled_householder_r_is_the_r_of_lapacks_qr(m, k, spread, seed):
    """The starts' compiled QR: |R| equals LAPACK's up to the rows' signs; RᵀR = AᵀA; R[0, 0] >= 0 (columns
    of norms over 10^spread); the library R factor of the step fit is LAPACK's R to the last bit, its first row's
    sign turned to make R[0, 0] >= 0, and leaves A alone."""
    from scipy.linalg import qr

    k = min(k, m)
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(m, k)) * 10.0 ** rng.uniform(-spread, spread, k)
    keep = a.copy()
    lib = r_factor(a)
    np.testing.assert_array_equal(a, keep)
    t = householder_r(np.array(a.T, order="C"))
    ref = qr(a, mode="r")[0][:k]
    scale = np.linalg.norm(a, axis=0)
    assert t[0, 0] >= 0.0 and lib[0, 0] >= 0.0 and lib.shape == (k, k)
    expected = ref.copy()
    if expected[0, 0] < 0.0:
        expected[0] = -expected[0]
    np.testing.assert_array_equal(lib, expected)
    assert np.allclose(np.tril(t, -1), 0.0)
    np.testing.assert_allclose(np.abs(t) / scale, np.abs(ref) / scale, atol=1e-12)
    np.testing.assert_allclose((t.T @ t) / np.outer(scale, scale), (a.T @ a) / np.outer(scale, scale), atol=1e-12)


def test_r_factor_of_a_zero_column_and_a_negative_first_entry():
    a = np.column_stack([-np.ones(50), np.zeros(50), np.arange(50.0)])
    t = householder_r(np.array(a.T, order="C"))
    assert t[0, 0] == pytest.approx(np.sqrt(50.0))
    assert t[1, 1] == 0.0
    np.testing.assert_allclose(t.T @ t, a.T @ a, atol=1e-9)


def test_small_least_squares_matches_lstsq_and_falls_back_when_rank_deficient():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(400, 4)), rng.normal(size=400)
    np.testing.assert_allclose(least_squares_small(a, b), np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-12)
    a[:, 3] = a[:, 0] + a[:, 1]          # rank 3: the minimum-norm solution, as lstsq gives it
    np.testing.assert_allclose(least_squares_small(a, b), np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-10)


def _step_problem(zeros, poles, n_zeros, n_poles, seed=0):
    """A 6-step train of D (3 µm/V, 20 nm noise) as the step fit sets it up: (problem, layout, lo, hi, starts)."""
    dyn = Dynamics(zeros=zeros, poles=poles)
    levels = [0.0, 4.0, -2.0, 7.0, 1.0, 9.0, 3.0]
    u = np.concatenate([np.full(300 if j == 0 else 600, lv) for j, lv in enumerate(levels)])
    b, a = dyn.sensor_tf(TS)
    rng = np.random.default_rng(seed)
    y = 0.4 + 3.0 * lfilter(b, a, u) + rng.normal(0.0, 0.02, u.size)
    prob = Problem.from_records([StepRecord(u, y, TS)])
    omega_lo, omega_hi = prob.omega_range()
    lay = Layout(n_zeros, n_poles, float(np.sqrt(omega_lo * omega_hi)), 1, prob.n_steps)
    lo, hi = lay.bounds(omega_lo, omega_hi)
    lay.lo_den, lay.hi_den = lo[:n_poles], hi[:n_poles]
    prob.set_rows(resolved_for(rough_tau_samples(prob), prob.n_steps))
    starts = ranked_starts(prob, lay, lo, hi, omega_lo, omega_hi, 2)
    return prob, lay, lo, hi, starts


def test_compressed_problem_carries_the_norm_the_normal_matrix_and_the_gradient():
    prob, lay, lo, hi, starts = _step_problem([-3000.0], [-400.0, -2500.0], 1, 2)
    theta = np.clip(starts[0], lo + 1e-9, hi - 1e-9) * 1.01          # off the optimum: a real gradient
    small = CompressedProblem(prob, lay)
    g, jg = small.residual(theta), small.jacobian(theta)
    r, j = prob.residual(theta, lay), prob.jacobian(theta, lay)
    assert g.shape == (lay.size + 1,) and jg.shape == (lay.size + 1, lay.size)
    assert np.linalg.norm(g) == pytest.approx(np.linalg.norm(r), rel=1e-12)
    scale = np.linalg.norm(j, axis=0)
    np.testing.assert_allclose((jg.T @ jg) / np.outer(scale, scale), (j.T @ j) / np.outer(scale, scale), atol=1e-10)
    np.testing.assert_allclose(jg.T @ g / scale, j.T @ r / scale, atol=1e-10 * np.linalg.norm(r))


@pytest.mark.parametrize("zeros, poles, nz, npl", [
    ([], [-300.0], 0, 1),
    ([-3000.0], [-400.0, -2500.0], 1, 2),
    ([], [-150.0 + 900.0j, -150.0 - 900.0j, -4000.0], 0, 3),
    ([-2500.0, 4000.0], [-300.0, -2200.0], 2, 2),
])
def test_levenberg_marquardt_on_n_plus_1_rows_lands_where_the_full_problem_does(zeros, poles, nz, npl):
    from scipy.optimize import least_squares

    prob, lay, lo, hi, starts = _step_problem(zeros, poles, nz, npl)
    opts = dict(x_scale="jac", method="lm", max_nfev=400, xtol=1e-10, ftol=1e-10, gtol=1e-10)
    theta0 = np.clip(starts[0], lo + 1e-9, hi - 1e-9)
    full = least_squares(prob.residual, theta0, jac=prob.jacobian, args=(lay,), **opts)
    small = CompressedProblem(prob, lay)
    comp = least_squares(small.residual, theta0, jac=small.jacobian, **opts)
    assert full.status > 0 and comp.status > 0
    assert comp.cost == pytest.approx(full.cost, rel=1e-9)
    resid = prob.residual(full.x, lay)
    cov, _ = parameter_covariance(resid, prob.jacobian(full.x, lay, central=True), resid / prob.weight)
    sigma = np.sqrt(np.diag(cov))
    assert np.all(np.abs(comp.x - full.x) <= 1e-3 * sigma + 1e-9 * np.abs(full.x))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), nz=st.integers(0, 2), n_steps=st.integers(1, 4))
def test_compiled_linear_start_is_the_numpy_one(seed, nz, n_steps):
    """The compiled linear start (numerator and levels for given poles) against the numpy formulation it
    replaces: column_stack, least squares, the pieces' weighted means by reduceat, the weighted squares."""
    from piezo_ident.identify.dynamics.starts import StartCache, Windows, linear_start

    rng = np.random.default_rng(seed)
    d = Dynamics([], [-300.0, -2500.0])
    u = np.repeat(rng.uniform(-5, 5, n_steps + 1), 600)
    u[:600] = 0.0
    b, a = d.sensor_tf(TS)
    y = 0.7 + lfilter(b, a, 2.0 * u) + rng.normal(0, 0.02, u.size)
    prob = Problem.from_records([StepRecord(u, y, TS, "x.csv", 0.0)])
    prob.set_rows(resolved_for(rough_tau_samples(prob), prob.n_steps))
    omega_lo, omega_hi = prob.omega_range()
    lay = Layout(nz, 2, float(np.sqrt(omega_lo * omega_hi)), 1, prob.n_steps)
    win = Windows(prob)
    td = lay.theta_den_from_poles(np.array([-250.0, -3000.0]) * rng.uniform(0.5, 2.0))
    rt, ct = StartCache().regressors_of(win, lay, td, 0.0)
    cost, theta = linear_start(win, lay, td, (rt, ct))
    # the numpy way
    gamma = np.linalg.lstsq(ct.T, win.wyc, rcond=None)[0]
    rest = win.prob.y - rt.T @ gamma
    levels = np.add.reduceat(win.w2 * rest, win.starts) / win.w2_sum
    cost_np = float(np.sum(win.w2 * (rest - levels[win.piece]) ** 2))
    theta_np = np.concatenate([td, gamma[1:] / gamma[0], levels[win.first_piece], gamma[0] * win.alpha0])
    assert cost == pytest.approx(cost_np, rel=1e-9)
    np.testing.assert_allclose(theta, theta_np, rtol=1e-8, atol=1e-12)


def test_linear_start_kernel_says_rank_deficient_and_not_finite():
    from piezo_ident.identify.dynamics.starts import _NOT_FINITE, _OK, _RANK_DEFICIENT, _linear_start

    rng = np.random.default_rng(2)
    ct = rng.normal(size=(2, 300))
    ct[1] = ct[0]
    rt, y, w2 = ct.copy(), rng.normal(size=300), np.ones(300)
    starts, w2_sum = np.array([0, 150]), np.array([150.0, 150.0])
    assert _linear_start(rt, ct, y, y, w2, starts, w2_sum)[0] == _RANK_DEFICIENT
    gamma = np.linalg.lstsq(ct.T, y, rcond=None)[0]
    status, g, levels, cost = _linear_start(rt, ct, y, y, w2, starts, w2_sum, gamma)
    assert status == _OK and np.array_equal(g, gamma)
    rest = y - rt.T @ gamma
    np.testing.assert_allclose(levels, [rest[:150].mean(), rest[150:].mean()], rtol=1e-12)
    rt[0, 7] = np.nan
    assert _linear_start(rt, ct, y, y, w2, starts, w2_sum)[0] == _NOT_FINITE


def test_the_r_factors_refuse_fewer_rows_than_columns():
    with pytest.raises(ValueError, match="rows"):
        householder_r(np.ones((5, 3)))
    with pytest.raises(ValueError, match="rows"):
        r_factor(np.ones((3, 5)))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), nz=st.integers(0, 2), n_records=st.integers(2, 3),
       delay=st.sampled_from([0.0, 1.0, 2.5]))
def test_compiled_linear_start_on_several_records_with_a_delay(seed, nz, n_records, delay):
    """As the one-record test, on several records (pieces of several records) and at a delay."""
    from piezo_ident.identify.dynamics.starts import StartCache, Windows, linear_start

    rng = np.random.default_rng(seed)
    d = Dynamics([], [-300.0, -2500.0])
    b, a = d.sensor_tf(TS)
    records = []
    for r in range(n_records):
        u = np.repeat(rng.uniform(-5, 5, 4), 500)
        u[:500] = 0.0
        records.append(StepRecord(u, 0.3 * r + lfilter(b, a, 2.0 * u) + rng.normal(0, 0.02, u.size), TS,
                                  f"r{r}.csv", 0.0))
    prob = Problem.from_records(records)
    prob.set_rows(resolved_for(rough_tau_samples(prob), prob.n_steps))
    omega_lo, omega_hi = prob.omega_range()
    lay = Layout(nz, 2, float(np.sqrt(omega_lo * omega_hi)), n_records, prob.n_steps, max_delay_samples=4.0)
    win = Windows(prob)
    td = lay.theta_den_from_poles(np.array([-250.0, -3000.0]) * rng.uniform(0.5, 2.0))
    rt, ct = StartCache().regressors_of(win, lay, td, delay)
    cost, theta = linear_start(win, lay, td, (rt, ct), delay)
    gamma = np.linalg.lstsq(ct.T, win.wyc, rcond=None)[0]
    rest = win.prob.y - rt.T @ gamma
    levels = np.add.reduceat(win.w2 * rest, win.starts) / win.w2_sum
    cost_np = float(np.sum(win.w2 * (rest - levels[win.piece]) ** 2))
    theta_np = np.concatenate([td, gamma[1:] / gamma[0], [delay], levels[win.first_piece], gamma[0] * win.alpha0])
    assert cost == pytest.approx(cost_np, rel=1e-9)
    np.testing.assert_allclose(theta, theta_np, rtol=1e-8, atol=1e-12)
