"""The ZOH sampling never raises on a trial point an optimiser may visit (issue 21: OverflowError in int_power).

A pole sent to infinity (``exp`` of a large log-frequency parameter) made the state matrix non-finite; the
matrix exponential turned its infinite norm into a whole number of squarings and numba's integer power
overflowed.  Now a non-finite matrix has an all-NaN exponential, which the fits reject as a step.
"""

import warnings

import numpy as np
import pytest
from scipy.linalg import expm

from piezo_ident.identify.dynamics.rational import RationalForm, _augmented_exp, zoh_sensor_tf
from piezo_ident.models.sampling import expm_small
from tests._frf_stages import polynomial_response


def _high_order(fast: float) -> tuple[RationalForm, np.ndarray]:
    form = RationalForm(2, 24, 1000.0)
    theta = np.zeros(26)
    theta[0:24:2] = np.linspace(0.0, 5.0, 12)
    theta[1:24:2] = np.log(0.05)
    theta[22] = fast                      # the last mode's log-frequency: exp(710) overflows to inf
    return form, theta


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_expm_small_of_a_non_finite_matrix_is_nan(bad):
    m = np.array([[-1.0, bad], [1.0, -2.0]])
    assert np.all(np.isnan(expm_small(m)))


@pytest.mark.parametrize("big", [1e3, 1e30, 1e300, 1.7e308])
def test_expm_small_of_a_huge_finite_matrix_does_not_raise(big):
    e = expm_small(np.array([[-big, 0.0], [0.0, -1.0]]))
    assert e[0, 0] == 0.0 and np.isfinite(e).all()


def test_expm_small_matches_scipy_on_an_ordinary_matrix():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 6)) * 3.0
    np.testing.assert_allclose(expm_small(m), expm(m), rtol=1e-12, atol=1e-12 * np.abs(expm(m)).max())


def test_24_poles_with_one_sent_to_infinity_sample_to_nan_not_a_traceback():
    form, theta = _high_order(710.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        b, a = zoh_sensor_tf(form, theta, 0.0, 1e-4)
        assert not np.all(np.isfinite(b))
        phi, _ = _augmented_exp(*form.state_space(theta)[:2], 1e-4)
        assert np.all(np.isnan(phi))
        g = polynomial_response(form, theta, 1.0, 0.0, np.array([10.0, 100.0]), 1e-4)
        assert not np.all(np.isfinite(g))


def test_24_fast_poles_times_the_sample_time_sample_finitely():
    form, theta = _high_order(60.0)       # a mode at 1e29 rad/s, |p| T = 1e25
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        b, a = zoh_sensor_tf(form, theta, 2.5e-4, 1e-4)
    assert np.all(np.isfinite(a))
