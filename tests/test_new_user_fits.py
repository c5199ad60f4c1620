"""A new user's list (issue #19), the fits: small steps, K·D(s) with its delay for python-control, one delay
convention for the step and the broadband fit, and weights that meet the invertibility constraint exactly.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from piezo_ident.errors import FitError, ModelError
from piezo_ident.identify.dynamics import StepRecord, fit_broadband, fit_step_dynamics
from piezo_ident.identify.dynamics.kinds import time_record_kind
from piezo_ident.identify.hysteresis.weights import _project_partial_sums
from piezo_ident.identify.steps import find_steps
from piezo_ident.models.dynamics import Dynamics

TS = 2e-4
REAL = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "yan9a-piezo-micromanipulator"


# --------------------------------------------------------------------------- small steps


def _train(sizes, hold: int = 600):
    return np.repeat(np.concatenate([[0.0], np.cumsum(sizes)]), hold)


@pytest.mark.parametrize("input_noise_v", [0.0, 0.76 / 5])
def test_a_step_train_with_steps_down_to_5x_the_noise_is_a_step_train(input_noise_v):
    # steps of 0.76 V in a ±10 V train were "not piecewise constant" (under 5 % of the range); with a measured
    # input whose noise makes 0.76 V five standard deviations, every step is still found and fitted
    rng = np.random.default_rng(3)
    sizes = [10, -0.76, 4, -7.5, 0.76, -3, 1.5, -1.5, 2.2, -8.0]
    u_true = _train(sizes)
    plant = Dynamics([], [-1500.0])
    b, a = plant.sensor_tf(TS)
    y = 3.0 * lfilter(b, a, u_true) + rng.normal(0, 0.02, u_true.size)
    u = u_true + rng.normal(0, input_noise_v, u_true.size)
    kind = time_record_kind(u, y, TS)
    assert kind.kind == "step" and kind.n_steps == len(sizes), kind
    steps = find_steps(u, y, TS)
    at = np.array([s.start_index for s in steps])
    true_at = 600 * np.arange(1, len(sizes) + 1)
    # a clean jump to the sample; a noisy one within the median filter's reach of it (a few samples)
    assert np.max(np.abs(at - true_at)) <= (0 if input_noise_v == 0 else 3), at
    np.testing.assert_allclose([s.delta_v for s in steps], sizes, atol=4 * max(input_noise_v, 1e-12) / np.sqrt(300))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_step_dynamics([StepRecord(u, y, TS)], n_zeros=0, n_poles=1).fitter
    assert sum(len(s) for s in fit.steps_) == len(sizes)                 # the fit uses every step
    assert fit.static_gain_ == pytest.approx(3.0, abs=3 * fit.static_gain_std_ + 2e-3)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_noise_and_sweeps_are_not_steps(seed):
    rng = np.random.default_rng(seed)
    with pytest.raises(Exception, match="no step"):
        find_steps(rng.normal(0, 1, 20_000), np.zeros(20_000), TS)
    t = np.arange(20_000) * TS
    sweep = 5 * np.sin(2 * np.pi * rng.uniform(0.1, 20) * t + rng.uniform(0, 6)) + rng.normal(0, 0.01, t.size)
    assert time_record_kind(sweep, sweep, TS).kind == "broadband"


# --------------------------------------------------------------------------- K·D(s) and its delay


def test_to_tf_is_k_d_with_a_pade_delay():
    import control

    d = Dynamics([-7461.0], [-2328.0, -172.0], delay_s=3e-4)
    assert control.dcgain(d.to_tf()) == pytest.approx(1.0, abs=1e-12)             # D(s): D(0) = 1
    g = d.to_tf(2.96)
    assert control.dcgain(g) == pytest.approx(2.96, rel=1e-12)
    w = np.array([10.0, 100.0, 1000.0])
    exact = 2.96 * d(1j * w) * np.exp(-1j * w * d.delay_s)
    for order, tol in ((1, 3e-3), (3, 1e-7)):
        h = d.to_tf(2.96, pade=order)
        assert control.dcgain(h) == pytest.approx(2.96, rel=1e-9)
        got = np.array([complex(h(1j * x)) for x in w])
        # the Padé approximant's phase error grows as (w tau)^(2N+1): (w tau)^3 / 12 = 2.3e-3 rad at w tau = 0.3
        # for N = 1
        assert np.max(np.abs(got / exact - 1)) < tol, order
    assert len(control.poles(d.to_tf(2.96, pade=3))) == 2 + 3
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ModelError, match="Padé order"):
            d.to_tf(pade=bad)
    with pytest.raises(ModelError, match="static gain"):
        d.to_tf(float("nan"))


def test_a_known_delay_is_recovered_the_same_by_the_step_and_the_broadband_fit():
    # one plant, 2.4 samples of input delay, seen once by a step train and once by a PRBS record
    delay_s = 2.4 * TS
    plant = Dynamics([], [-3000.0, -800.0], delay_s=delay_s)
    b, a = plant.sensor_tf(TS)
    rng = np.random.default_rng(7)
    k = 2.5
    u_step = _train([4.0, -2.0, 5.0, -6.0], hold=400)
    y_step = k * lfilter(b, a, u_step) + rng.normal(0, 0.005, u_step.size)
    u_prbs = np.repeat(rng.choice([-0.5, 0.5], 1500), 4)
    y_prbs = k * lfilter(b, a, u_prbs) + rng.normal(0, 0.005, u_prbs.size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        step = fit_step_dynamics([StepRecord(u_step, y_step, TS)], n_zeros=0, n_poles=2, delay="fit").fitter
        broad = fit_broadband(u_prbs, y_prbs, TS, n_zeros=0, n_poles=2)
    # both carry the delay on their Dynamics (the one convention: D(s) exp(-s delay_s), sensor read first)
    assert broad.dynamics.delay_s == broad.delay_s
    assert step.dynamics_.delay_s == step.delay_s_
    for fitted in (step.dynamics_.delay_s, broad.dynamics.delay_s):
        assert fitted == pytest.approx(delay_s, abs=0.2 * TS)          # within a fifth of a sample
    assert step.dynamics_.delay_s == pytest.approx(broad.dynamics.delay_s, abs=0.2 * TS)
    # and the python-control forms of the two fits agree with each other where the paths are excited
    g_step, g_broad = step.to_tf(pade=3), broad.to_tf(pade=3)
    for w in (100.0, 1000.0):
        assert abs(complex(g_step(1j * w)) / complex(g_broad(1j * w)) - 1) < 0.02


# --------------------------------------------------------------------------- the partial sums of the weights


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 30), seed=st.integers(0, 10_000), short_rel=st.floats(1e-9, 1e-5))
def test_weights_a_tolerance_below_the_bound_are_projected_onto_it_exactly(n, seed, short_rel):
    rng = np.random.default_rng(seed)
    eps = 10.0 ** rng.uniform(-4, 0)
    sums = eps + np.abs(rng.normal(0, 1, n)) * rng.choice([0.0, 1.0], n)        # some exactly at the bound
    low = rng.random(n) < 0.5
    sums[low] = eps * (1 - short_rel)                                          # a solver's tolerance below it
    w = np.diff(sums, prepend=0.0)
    allowed = np.full(n, 1e-4 * eps)
    new, shortfall = _project_partial_sums(w, eps, allowed)
    assert np.all(np.cumsum(new) >= eps)                                       # exactly, in floating point
    assert np.max(np.abs(np.cumsum(new) - np.cumsum(w))) <= 2 * short_rel * eps + 2e-9 * eps + 1e-12 * np.max(sums)
    # the shortfall made up: the solver's, or only the rounding of weights rebuilt from sums that sat on the bound
    if low.any():
        assert shortfall == pytest.approx(short_rel * eps, rel=1e-3, abs=1e-14 * np.max(sums))   # to rounding
    else:
        assert 0.0 <= shortfall <= 1e-12 * max(eps, np.max(sums))


def test_weights_far_below_the_bound_are_a_fit_error():
    w = np.array([1.0, -0.9995])          # S_2 = 5e-4 under a bound of 1e-3: far beyond a solver's tolerance
    with pytest.raises(FitError, match="partial sums go below 0.001 by more than its tolerance"):
        _project_partial_sums(w, 1e-3, np.full(2, 1e-9))
    same, shortfall = _project_partial_sums(np.array([1.0, 0.5]), 1e-3, np.full(2, 1e-9))
    assert shortfall == 0.0 and same.tolist() == [1.0, 0.5]


@pytest.mark.slow
@pytest.mark.skipif(not REAL.is_dir(), reason=f"the real recordings are not at {REAL}")
@pytest.mark.parametrize("operators", [10, 20, 30])
def test_a_real_record_gives_weights_that_meet_the_constraint_exactly(operators):
    from piezo_ident.identify.hysteresis.from_files import fit_axis_hysteresis

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_axis_hysteresis(REAL / "Model_Vi_Do.dat", "y", input_col="1", output_col="5", time_col="none",
                                  sample_time_s=0.005, operators=operators, voltage_limits_v=(0.0, 3.6))
    model, solver = fit.fitter.model_, fit.section["fit"]["solver"]
    sign = -1.0 if model.is_decreasing() else 1.0
    assert model.is_invertible()
    assert np.all(sign * model.partial_sums() >= solver["eps"] * (1 - 1e-12))


# --------------------------------------------------------------------------- the hysteresis figures


def test_the_hysteresis_figures_show_the_data_on_top_and_say_what_the_right_panel_is(tmp_path, monkeypatch):
    import pandas as pd

    from piezo_ident.identify.hysteresis.from_files import fit_axis_hysteresis
    from piezo_ident.report import hysteresis as report

    t = np.arange(5000) * TS
    u = 5.0 * np.sin(2 * np.pi * 2.0 * t)
    y = 3.0 * u + 2.0 * np.sin(2 * np.pi * 2.0 * t - 0.5) + np.random.default_rng(0).normal(0, 0.05, t.size)
    pd.DataFrame({"t": t, "u_y": u, "y": y}).to_csv(tmp_path / "sine.csv", index=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = fit_axis_hysteresis(tmp_path / "sine.csv", "y", operators=5, voltage_limits_v=(-5.0, 5.0))
    figures = {}

    def keep(fig, path, **kw):
        figures[Path(path).name] = fig
        return Path(path)

    monkeypatch.setattr(report, "save_figure", keep)
    report.plot_fit(fit, tmp_path)
    loops = figures["hysteresis_y_loops.png"].axes[0]
    lines = {ln.get_label(): ln for ln in loops.get_lines()}
    measured, model = lines["measured"], next(ln for k, ln in lines.items() if k.startswith("PI model"))
    assert measured.get_zorder() > model.get_zorder()                 # the data drawn over the model
    assert model.get_alpha() is not None and model.get_alpha() < 1    # the model translucent
    right = figures["hysteresis_y_compensated.png"].axes[1]
    labels = [ln.get_label() for ln in right.get_lines()]
    assert any("fit residual" in lab for lab in labels) and "measured" not in labels, labels
    assert "predicted from the fit" in right.get_title() and "H(u)" in right.get_xlabel()
