"""The sampled fits' compiled model (identify/dynamics/sampled.py) against the plain way (zoh_sensor_tf, sampled_response).

The kernel repeats the plain path's floating-point operations in their order, so on one machine the two
agree to the last bit (checked here with 1e-13 relative: a few rounding errors, where a porting slip
shows as 1e-6 or worse); the fits built on it then choose the same orders and land on the same numbers.
The finite-difference Jacobian of the sampled frequency-response residual, all columns in one call, is
held to the column-by-column differences of the plain residual the same way.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.identify.dynamics.frequency import _FrfData, _OrderFitter
from piezo_ident.identify.dynamics.rational import RationalForm, sampled_response
from piezo_ident.identify.dynamics.sampled import sampled_ratios

TS = 1e-4
OMEGA = 2 * np.pi * np.geomspace(5.0, 0.5 / TS, 200)
ZINV = np.exp(-1j * OMEGA * TS)


def _form(n_zeros: int, n_poles: int, rng) -> tuple[RationalForm, np.ndarray]:
    scales = rng.uniform(2e3, 3e4, n_zeros // 2 + n_zeros % 2)
    form = RationalForm(n_zeros, n_poles, float(np.sqrt(OMEGA[0] * OMEGA[-1])), zero_scales=scales)
    theta = rng.normal(size=form.size)
    for q in range(form.n_pq):                 # damping from 1e-3 to beyond 1 (two real poles)
        theta[2 * q + 1] = rng.uniform(np.log(1e-3), np.log(3.0))
    return form, theta


@settings(max_examples=150, deadline=None)
@given(n_poles=st.integers(1, 8), zeros_frac=st.floats(0.0, 1.0), delay_samples=st.floats(0.0, 6.0),
       whole=st.booleans(), seed=st.integers(0, 2**31 - 1))
def test_sampled_ratios_are_the_sampled_response(n_poles, zeros_frac, delay_samples, whole, seed):
    rng = np.random.default_rng(seed)
    n_zeros = int(round(zeros_frac * n_poles))
    form, theta = _form(n_zeros, n_poles, rng)
    delay_s = (np.floor(delay_samples) if whole else delay_samples) * TS
    plain = sampled_response(form, theta, 1.0, delay_s, OMEGA, TS)
    fast = sampled_ratios(form, theta[None, :], np.array([delay_s]), TS, ZINV)[0]
    np.testing.assert_allclose(fast, plain, rtol=1e-13, atol=0)


def test_many_rows_at_once_are_each_row_alone():
    rng = np.random.default_rng(3)
    form, theta = _form(3, 5, rng)
    thetas = theta + 0.1 * rng.normal(size=(7, theta.size))
    delays = rng.uniform(0.0, 4.0, 7) * TS
    rows = sampled_ratios(form, thetas, delays, TS, ZINV)
    for i in range(7):
        np.testing.assert_array_equal(rows[i], sampled_ratios(form, thetas[i][None, :], delays[i:i + 1], TS, ZINV)[0])
        np.testing.assert_allclose(rows[i], sampled_response(form, thetas[i], 1.0, delays[i], OMEGA, TS),
                                   rtol=1e-13, atol=0)


@pytest.mark.parametrize("n_zeros, n_poles, delay_samples", [(0, 2, 1.3), (1, 3, 2.0), (2, 4, 0.0), (3, 5, 0.6)])
def test_sampled_jacobian_is_the_plain_forward_differences(n_zeros, n_poles, delay_samples):
    rng = np.random.default_rng(n_poles)
    form, theta = _form(n_zeros, n_poles, rng)
    h = sampled_response(form, theta, 1.7, delay_samples * TS, OMEGA, TS) * (1 + 0.02 * rng.normal(size=OMEGA.size))
    data = _FrfData.build(OMEGA / (2 * np.pi), h, None, TS, True, 10 * TS)
    fitter = _OrderFitter(data, strict=True)
    x = np.concatenate([theta + 0.05 * rng.normal(size=theta.size), [1.1, delay_samples + 0.2]])
    k_unit = 1.5

    def plain_residual(xi):
        g = sampled_response(form, xi[:-2], xi[-2] * k_unit, xi[-1] * TS, OMEGA, TS)
        r = data.weight * (g / data.h - 1.0)
        return np.concatenate([r.real, r.imag])

    base = plain_residual(x)
    np.testing.assert_allclose(fitter.residual(form, k_unit, x), base, rtol=0, atol=1e-13 * np.max(np.abs(base)))
    jac = fitter.jacobian(form, k_unit, x, base=base)
    for i in range(x.size):
        if i == x.size - 2:                    # the gain's column is exact: r + w is proportional to the gain
            col = (base + np.concatenate([data.weight, np.zeros_like(data.weight)])) / x[i]
        else:
            step = 1e-7 * max(1.0, abs(x[i]))
            xp = x.copy()
            xp[i] += step
            col = (plain_residual(xp) - base) / step
        # a rounding error of the residual (1e-16 of it) divided by the step (1e-7)
        np.testing.assert_allclose(jac[:, i], col, rtol=0, atol=1e-8 * np.max(np.abs(base)) + 1e-8 * np.max(np.abs(col)))
    np.testing.assert_array_equal(jac, fitter.jacobian(form, k_unit, x))
