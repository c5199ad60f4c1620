"""The compiled sampled model of a step-fit layout against the step-by-step computation it replaces."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from piezo_ident.identify.dynamics.layout import Layout

TS = 2e-4


@settings(max_examples=300, deadline=None)
@given(nz=st.integers(0, 4), extra=st.integers(0, 3), delay=st.sampled_from([None, 0.0, 2.0, 3.7]),
       at=st.sampled_from([None, 0.0, 1.0, 2.0, 0.35, 1.5, 3.7]), seed=st.integers(0, 2**31 - 1),
       clip=st.booleans())
def test_compiled_sensor_tf_is_the_step_by_step_one(nz, extra, delay, at, seed, clip):
    n_poles = max(nz, 1) + extra
    lay = Layout(nz, n_poles, 2000.0, 1, 2, delay)
    if clip:                                 # the pole range an order search sets, often active
        lo, hi = lay.bounds(5.0, 5e4)
        lay.lo_den, lay.hi_den = lo[:n_poles], hi[:n_poles]
    theta = np.random.default_rng(seed).normal(scale=1.5, size=lay.size)
    if lay.n_delay and at is not None:           # whole delays (m >= 1, no fraction) as well as fractional ones
        theta[lay.delay_slice] = min(at, lay.max_delay)
    b, a = lay.sensor_tf(theta, TS)
    b_ref, a_ref = lay.sensor_tf_steps(theta, TS)
    assert b.shape == b_ref.shape and a.shape == a_ref.shape
    assert b[0] == 0.0 and a[0] == 1.0
    # rounding only: exp and the convolution's sums may differ in the last bits (each coefficient against its
    # own size, and against the largest for those that cancel to nearly nothing)
    np.testing.assert_allclose(b, b_ref, rtol=1e-9, atol=1e-13 * np.max(np.abs(b_ref)))
    np.testing.assert_allclose(a, a_ref, rtol=1e-9, atol=1e-13 * np.max(np.abs(a_ref)))
    if nz < n_poles and lay.delay_samples(theta) % 1.0 == 0.0:
        assert b[-1] == 0.0                  # strictly proper without a fractional delay: exactly zero


def test_a_point_that_divides_by_zero_is_nan_not_an_exception():
    """Without a pole range a pair can reach a0 = 0 (e^-800): numpy's inf/nan, which the optimisers reject."""
    lay = Layout(0, 2, 2000.0, 1, 1)
    theta = np.array([-800.0, -800.0, 0.0, 0.0])
    b, a = lay.sensor_tf(theta, TS)
    with np.errstate(all="ignore"):
        b_ref, a_ref = lay.sensor_tf_steps(theta, TS)
    assert not np.all(np.isfinite(np.r_[b, a])) and not np.all(np.isfinite(np.r_[b_ref, a_ref]))


def test_a_layout_with_more_zeros_than_poles_is_refused():
    with pytest.raises(ValueError, match="zeros <= poles"):
        Layout(3, 2, 2000.0, 1, 1)


def test_forward_points_are_the_points_finite_differences_moves():
    from piezo_ident.identify.dynamics.numdiff import finite_differences, forward_points

    x = np.array([0.3, -250.0, 1e-9, 4.0])
    seen = []
    finite_differences(lambda p: seen.append(np.array(p)) or 0.0, x, [0, 1, 3], base=0.0)
    steps, points = forward_points(x, [0, 1, 3])
    np.testing.assert_array_equal(points, np.array(seen))
    np.testing.assert_array_equal(steps, [1e-6, 2.5e-4, 4e-6])
