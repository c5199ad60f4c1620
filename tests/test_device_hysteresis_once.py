"""simulate_plan computes each path's hysteresis output once: the static map it keeps and the measured output
made from it (Cantilever.through_dynamics) are bit for bit what Cantilever.noiseless_output / simulate give
(the simulated device of any number of axes, simulate/plant.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from _axes_plan_devices import stage, stack
from piezo_ident.models.hysteresis import delayed
from piezo_ident.models.play import pi_output


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), three=st.booleans())
def test_through_dynamics_of_the_hysteresis_outputs_is_the_noiseless_output(seed, three):
    dev = stage() if three else stack()
    rng = np.random.default_rng(seed)
    n = 3000
    u = {ax: np.cumsum(rng.normal(0.0, 0.4, n)).clip(-12.0, 12.0) for ax in dev.axes}   # past the limits too
    h = {(i, o): pi_output(delayed(np.clip(u[i], *dev.limits(i)), p.hysteresis.delay_samples), p.hysteresis.radii,
                           p.hysteresis.weights, p.hysteresis.offset, p.hysteresis.initial_state)
         for (i, o), p in dev.paths.items()}
    direct, once = dev.noiseless_output(u), dev.through_dynamics(h)
    assert set(direct) == set(once) == set(dev.axes)
    for ax in dev.axes:
        np.testing.assert_array_equal(once[ax], direct[ax])
    a, b = dev.simulate(u, np.random.default_rng(seed)), dev.measure(once, np.random.default_rng(seed))
    for ax in dev.axes:
        np.testing.assert_array_equal(a[ax], b[ax])
