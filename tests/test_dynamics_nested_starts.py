"""The order search's nested starts (StartCache.nested_starts): a larger order starts where a smaller one ended.

One zero more is the smaller fit with a zero at infinity (the same model: the same residual to rounding); one
pole more adds a real pole three times faster than the fastest (at most 2 / T).  In a search, every candidate
without a delay that nests a fitted smaller one then fits at least as well as it.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.dynamics import StepFit
from piezo_ident.identify.dynamics.layout import Layout
from piezo_ident.identify.dynamics.orders import choose_orders
from piezo_ident.identify.dynamics.records import as_step_records
from piezo_ident.identify.dynamics.rows import Problem
from piezo_ident.identify.dynamics.starts import StartCache
from piezo_ident.models.dynamics import Dynamics

TS = 2e-4


def _steps(dyn: Dynamics, seed: int, noise_um: float = 0.02):
    from scipy.signal import lfilter

    u = np.concatenate([np.zeros(100), np.full(300, 6.0), np.full(300, -4.0), np.full(300, 2.0)])
    b, a = dyn.sensor_tf(TS)
    y = 0.4 + 3.0 * lfilter(b, a, u) + np.random.default_rng(seed).normal(0.0, noise_um, u.size)
    return u, y, TS


def _fitted(data, nz, npl, cache):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return StepFit(nz, npl, max_nfev=120).fit(data, starts=cache, uncertainty=False)


def _residual(data, fit, nz, npl, theta):
    prob = Problem.from_records(as_step_records(data))
    prob.set_rows(fit.metrics_.resolved_samples_per_step)
    lo, hi = prob.omega_range()
    lay = Layout(nz, npl, float(np.sqrt(lo * hi)), len(prob.records), prob.n_steps)
    return prob.residual(theta, lay), lay, prob


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_one_zero_more_starts_on_the_smaller_fit_itself(seed):
    data = _steps(Dynamics([-4000.0], [-300.0, -2500.0]), seed)
    cache = StartCache()
    small = _fitted(data, 1, 2, cache)
    r_small, lay_small, prob = _residual(data, small, 1, 2, small.theta_)
    lay = Layout(2, 2, lay_small.omega, lay_small.n_records, lay_small.n_steps)
    lo, hi = lay.bounds(*prob.omega_range())
    (start,) = [s for s in cache.nested_starts(lay, lo, hi, TS) if s[lay.num_slice][-1] == 0.0]
    assert start[lay.num_slice][-1] == 0.0
    r_start = prob.residual(start, lay)
    np.testing.assert_allclose(r_start, r_small, rtol=0, atol=1e-9 * np.max(np.abs(r_small)))


def test_one_pole_more_adds_the_stated_real_pole():
    data = _steps(Dynamics([], [-300.0, -2500.0]), 3)
    cache = StartCache()
    small = _fitted(data, 0, 2, cache)
    _, lay_small, prob = _residual(data, small, 0, 2, small.theta_)
    lay = Layout(0, 3, lay_small.omega, lay_small.n_records, lay_small.n_steps)
    lo, hi = lay.bounds(*prob.omega_range())
    (start,) = cache.nested_starts(lay, lo, hi, TS)
    poles = np.sort_complex(lay.poles(start[lay.den_slice]))
    fastest = np.max(np.abs(small.dynamics_.poles))
    expected = np.sort_complex(np.append(small.dynamics_.poles, -min(3.0 * fastest, 2.0 / TS)))
    np.testing.assert_allclose(poles, expected, rtol=1e-9)
    np.testing.assert_array_equal(start[lay.np_:], small.theta_[lay_small.np_:])      # the rest as fitted


def test_no_nested_start_without_the_smaller_fit_or_with_other_records():
    data = _steps(Dynamics([], [-300.0, -2500.0]), 4)
    cache = StartCache()
    lay = Layout(1, 2, 100.0, 1, 3)
    lo, hi = lay.bounds(1.0, 1e5)
    assert cache.nested_starts(lay, lo, hi, TS) == []
    _fitted(data, 0, 2, cache)
    other = Layout(1, 2, 100.0, 1, 5)                  # two steps more: not the same records
    assert cache.nested_starts(other, *other.bounds(1.0, 1e5), TS) == []


@pytest.mark.parametrize("truth", [Dynamics([-4000.0], [-300.0, -2500.0]),
                                   Dynamics([], [complex(-400.0, 1500.0), complex(-400.0, -1500.0)])])
def test_every_candidate_fits_at_least_as_well_as_the_fitted_one_it_nests(truth):
    data = _steps(truth, 11)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        _, extra = choose_orders(data, None, None, delay="none")
    rms = {(r["zeros"], r["poles"]): r["residual_rms_um"] for r in extra["order_selection"]["candidates"]
           if "error" not in r}
    pairs = [(zp, smaller) for zp in rms for smaller in ((zp[0] - 1, zp[1]), (zp[0], zp[1] - 1)) if smaller in rms]
    assert pairs
    for zp, smaller in pairs:
        assert rms[zp] <= rms[smaller] * (1 + 1e-6), (zp, smaller, rms[zp], rms[smaller])
