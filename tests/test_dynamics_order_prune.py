"""Refinements cut once a pole parameter is beyond its range: the same verdicts and orders as run to their end.

A pole parameter beyond the upper end of its range no longer changes the model (it is clipped), so its
Jacobian column is zero and Levenberg-Marquardt leaves it there: the refinement is known to end with a
pole the data cannot show, and the order search can stop it (``refine.CUT_BEYOND_RANGE``, off by default:
its docstring says why).  These tests hold
the cut search to the reference that runs every refinement to its end: every candidate's verdict, BIC and
the chosen fit exactly equal (the cut only skips work whose outcome is decided).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

import piezo_ident.identify.dynamics.compressed as compressed
import piezo_ident.identify.dynamics.refine as refine
from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.dynamics import fit_step_dynamics
from piezo_ident.identify.dynamics.checks import OrdersNotSupported, check_poles_resolved
from piezo_ident.identify.dynamics.compressed import pole_beyond_range
from piezo_ident.identify.dynamics.layout import Layout
from piezo_ident.identify.dynamics.records import as_step_records
from piezo_ident.identify.dynamics.rows import Problem
from piezo_ident.models.dynamics import Dynamics

TS = 2e-4
DATASET = Path(__file__).resolve().parents[1] / "datasets" / "paper-cantilever"


def _layout(nz: int, npl: int, omega_lo: float, omega_hi: float, n_steps: int = 1) -> tuple:
    lay = Layout(nz, npl, float(np.sqrt(omega_lo * omega_hi)), 1, n_steps)
    lo, hi = lay.bounds(omega_lo, omega_hi)
    lay.lo_den, lay.hi_den = lo[:npl], hi[:npl]
    return lay, lo, hi


@settings(max_examples=60, deadline=None)
@given(npl=st.integers(1, 6), ts=st.floats(1e-6, 1e-2), lo_ratio=st.floats(1e-7, 1e-2),
       u=st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6), which=st.integers(0, 5), past=st.floats(1e-6, 5.0))
def test_a_pole_parameter_beyond_its_range_makes_a_pole_the_data_cannot_show_whatever_the_others(
        npl, ts, lo_ratio, u, which, past):
    omega_hi = 20.0 / ts                                    # Problem.omega_range
    lay, lo, hi = _layout(0, npl, lo_ratio * omega_hi, omega_hi)
    theta = lo.copy()
    # inside the range, its ends included (lo + 1.0 * (hi - lo) can round one step above hi)
    theta[:npl] = np.clip(lo[:npl] + np.array(u[:npl]) * (hi[:npl] - lo[:npl]), lo[:npl], hi[:npl])
    assert not pole_beyond_range(theta, lay, ts)            # inside the range: nothing is decided
    j = which % npl
    theta[j] = hi[j] + past
    assert pole_beyond_range(theta, lay, ts)
    with pytest.raises(OrdersNotSupported):
        check_poles_resolved(lay.poles(np.clip(theta[:npl], lo[:npl], hi[:npl])), ts, npl)


def _steps(dyn: Dynamics, levels_v, segment: int, noise_um: float, seed: int, gain: float = 3.0):
    u = np.concatenate([np.zeros(100)] + [np.full(segment, lv) for lv in levels_v])
    b, a = dyn.sensor_tf(TS)
    rng = np.random.default_rng(seed)
    y = 0.5 + gain * lfilter(b, a, u) + rng.normal(0.0, noise_um, u.size)
    return u, np.round(y / 0.002) * 0.002


@settings(max_examples=20, deadline=None)
@given(npl=st.integers(1, 3), which=st.integers(0, 2), seed=st.integers(0, 2**31 - 1))
def test_beyond_its_range_a_pole_parameter_has_a_zero_jacobian_column(npl, which, seed):
    rng = np.random.default_rng(seed)
    u, y = _steps(Dynamics([], [-900.0, -3000.0]), [5.0, -2.0], 400, 0.01, seed)
    prob = Problem.from_records(as_step_records((u, y, TS)))
    prob.set_rows(200)
    lay, lo, hi = _layout(1, npl, *prob.omega_range(), n_steps=prob.n_steps)
    theta = rng.normal(0.0, 1.0, lo.size)                  # the levels and amplitudes: unbounded
    theta[:npl] = lo[:npl] + rng.uniform(0.2, 0.8, npl) * (hi[:npl] - lo[:npl])
    j = which % npl
    theta[j] = hi[j] + rng.uniform(1e-3, 3.0)
    jac = prob.jacobian(theta, lay)
    assert np.all(jac[:, j] == 0.0)
    assert np.any(jac[:, [k for k in range(lay.n_dyn) if k != j]] != 0.0)


def _search(data, cut: bool, monkeypatch) -> tuple:
    """The order search's table and chosen fit, with or without cutting refinements; how many were cut."""
    cuts = []
    original = compressed.CompressedProblem.jacobian

    def counting(self, theta):
        try:
            return original(self, theta)
        except compressed.PoleBeyondRange:
            cuts.append(1)
            raise

    monkeypatch.setattr(refine, "CUT_BEYOND_RANGE", cut)
    monkeypatch.setattr(compressed.CompressedProblem, "jacobian", counting)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        res = fit_step_dynamics(data)
    monkeypatch.undo()
    sel = res.section["order_selection"]
    verdicts = [(r["zeros"], r["poles"], r["delay"], r.get("bic"), "error" in r) for r in sel["candidates"]]
    return verdicts, sel["chosen"], res.fitter.theta_, res.fitter.covariance_, len(cuts)


def _assert_same(cut, full):
    assert cut[0] == full[0]                 # every candidate: the same verdict, the same BIC to the last bit
    assert cut[1] == full[1]
    np.testing.assert_array_equal(cut[2], full[2])
    np.testing.assert_array_equal(cut[3], full[3])


def test_the_embedded_single_steps_same_verdicts_orders_and_fit_with_cuts(monkeypatch):
    from piezo_ident.io.recording import load_axis_data

    n_cut = 0
    for name, axis in (("step_z_10V", "z"), ("step_y_10V", "y")):
        data = load_axis_data(DATASET / f"{name}.csv.gz", axis)
        cut, full = _search(data, True, monkeypatch), _search(data, False, monkeypatch)
        _assert_same(cut, full)
        assert full[4] == 0
        n_cut += cut[4]
    assert n_cut > 0                         # the embedded steps have candidates whose poles run out of range


@pytest.mark.slow
@settings(max_examples=8, deadline=None)
@given(kind=st.integers(0, 3), f1=st.floats(np.log(60.0), np.log(400.0)), ratio=st.floats(np.log(3.0), np.log(12.0)),
       zeta=st.floats(0.1, 0.7), zero=st.floats(np.log(1500.0), np.log(8000.0)), noise=st.floats(0.003, 0.03),
       seed=st.integers(0, 2**31 - 1))
def test_simulated_plants_same_verdicts_orders_and_fit_with_cuts(kind, f1, ratio, zeta, zero, noise, seed):
    p1 = -2 * np.pi * np.exp(f1)
    fast = p1 * np.exp(ratio)
    wn = abs(fast)
    pair = [complex(-zeta * wn, wn * np.sqrt(1 - zeta**2)), complex(-zeta * wn, -wn * np.sqrt(1 - zeta**2))]
    zeros, poles = [([], [p1]), ([], [p1, fast]), ([-np.exp(zero)], pair), ([], [p1] + pair)][kind]
    u, y = _steps(Dynamics(zeros, poles), [8.0, 3.0], max(600, int(8 / abs(p1) / TS)), noise, seed)
    with pytest.MonkeyPatch.context() as mp:
        cut, full = _search((u, y, TS), True, mp), _search((u, y, TS), False, mp)
    _assert_same(cut, full)
