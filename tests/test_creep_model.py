"""The creep model: its sampled lags, its sections and their exact inverse, D(s) C(s), the file section."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.signal import sosfilt

from piezo_ident.errors import ModelError
from piezo_ident.models.creep import Creep, per_decade
from piezo_ident.models.dynamics import paper_dynamics

TS = 2e-4


def test_step_response_matches_the_sampled_lags_and_the_sections():
    c = per_decade(0.01)
    x = np.r_[np.zeros(5), np.ones(int(100 / TS))]
    y = c.simulate(x, TS)
    t = (np.arange(x.size) - 5) * TS
    # the lag is the continuous one driven by a held input: exact at the samples
    assert np.max(np.abs(y[5:] - c.step_response(t[5:]))) < 1e-12
    assert np.max(np.abs(sosfilt(c.sos(TS), x) - y)) < 1e-10
    assert c.step_response(1e9) == pytest.approx(c.static_factor, rel=1e-15)


def test_one_percent_per_decade():
    c = per_decade(0.01)
    r = c.step_response(np.array([0.3, 3.0, 30.0]))
    assert np.allclose(np.diff(r), 0.01, atol=0.001)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 0.2), min_size=1, max_size=9), st.floats(1e-5, 1e-2))
def test_inverse_sections_undo_the_creep_to_rounding(weights, ts):
    tau = np.logspace(-1, 2, len(weights)) if len(weights) > 1 else np.array([3.0])
    c = Creep(tau, weights)
    x = np.cumsum(np.random.default_rng(len(weights)).normal(size=4000))
    y = sosfilt(c.sos(ts), x)
    back = sosfilt(c.inverse_sos(ts), y)
    assert np.max(np.abs(back - x)) < 1e-9 * np.max(np.abs(x))
    # DC gains of the sections: the product is C(0) (the poles are 2e-7 from z = 1 at the smallest step)
    s = c.sos(ts)
    dc = np.prod(np.sum(s[:, :3], axis=1) / np.sum(s[:, 3:], axis=1))
    assert dc == pytest.approx(c.static_factor, rel=1e-8)
    # every zero inside the unit circle: a stable inverse
    dz, dp = c.sampled_zeros_poles(ts)
    assert np.all(dz > 0) and np.all(dz < 2.0)


def test_continuous_zeros_are_the_roots_of_c():
    c = Creep([0.2, 2.0, 20.0], [0.05, 0.0, 0.1])
    z, p = c.zeros_and_poles()
    assert p.size == 2 and z.size == 2
    assert np.max(np.abs(c(z))) < 1e-12
    d, k = c.with_dynamics(paper_dynamics()["y"])
    assert k == pytest.approx(1.15)
    w = 1j * np.logspace(-3, 4, 30)
    assert np.allclose(d(w) * k, paper_dynamics()["y"](w) * c(w), rtol=1e-10)


def test_bad_sections_refused_and_round_trip():
    with pytest.raises(ModelError, match=">= 0"):
        Creep([1.0, 2.0], [0.1, -0.1])
    with pytest.raises(ModelError, match="increasing"):
        Creep([2.0, 1.0], [0.1, 0.1])
    with pytest.raises(ModelError, match="not valid"):
        Creep.from_dict({"weights": [0.1]})
    c = Creep([1.0, 10.0], [0.01, 0.02], extra={"note": "x"})
    back = Creep.from_dict(c.to_dict())
    assert np.array_equal(back.weights, c.weights) and np.array_equal(back.time_constants_s, c.time_constants_s)
    assert back.extra == {"note": "x"}
    assert Creep([1.0], [0.0]).sos(TS).tolist() == [[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]]
