"""The compiled sampled model of a step-fit layout against the step-by-step computation it replaces."""

import numpy as np
from hypothesis import given, settings, strategies as st

from piezo_ident.identify.dynamics.layout import Layout

TS = 2e-4


@settings(max_examples=300, deadline=None)
@given(nz=st.integers(0, 4), extra=st.integers(0, 3), delay=st.sampled_from([None, 0.0, 2.0, 3.7]),
       seed=st.integers(0, 2**31 - 1), clip=st.booleans())
def test_compiled_sensor_tf_is_the_step_by_step_one(nz, extra, delay, seed, clip):
    n_poles = max(nz, 1) + extra
    lay = Layout(nz, n_poles, 2000.0, 1, 2, delay)
    if clip:                                 # the pole range an order search sets, often active
        lo, hi = lay.bounds(5.0, 5e4)
        lay.lo_den, lay.hi_den = lo[:n_poles], hi[:n_poles]
    theta = np.random.default_rng(seed).normal(scale=1.5, size=lay.size)
    b, a = lay.sensor_tf(theta, TS)
    b_ref, a_ref = lay.sensor_tf_steps(theta, TS)
    assert b.shape == b_ref.shape and a.shape == a_ref.shape
    assert b[0] == 0.0 and a[0] == 1.0
    # rounding only: exp and the convolution's sums may differ in the last bits
    np.testing.assert_allclose(b, b_ref, rtol=0, atol=1e-12 * np.max(np.abs(b_ref)))
    np.testing.assert_allclose(a, a_ref, rtol=0, atol=1e-12 * np.max(np.abs(a_ref)))
    if nz < n_poles and lay.delay_samples(theta) % 1.0 == 0.0:
        assert b[-1] == 0.0                  # strictly proper without a fractional delay: exactly zero
