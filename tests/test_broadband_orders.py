"""Broadband fits above 8 poles (issue 21): the modal ZOH simulation and the recovery of a 12-pole stage.

The records are simulated by tests/_broadband_stages.py (partial fractions through scipy's lfilter with complex
first-order sections, independent of the fit's compiled simulation).  Tolerances: the simulation agrees with
the independent one to 1e-9 of the response's range (rounding of two different evaluation orders); the fit's
modes within 1 % in frequency (the issue's goal), K within 1 %, its delay within a tenth of a sample, its
residual within 5 % of the 2 nm noise (the residual of the truth is the noise itself: 1e5 samples put its RMS
within 0.5 % of 2 nm).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.identify.dynamics import fit_broadband
from piezo_ident.identify.dynamics.modal import modal_response
from piezo_ident.models.dynamics import Dynamics
from tests._broadband_stages import TS, periodic_multisine, simulate, six_mode_stage
from tests._frf_stages import Stage, mode

NOISE_UM = 0.002


@settings(max_examples=25, deadline=None)
@given(f1=st.floats(50.0, 3000.0), z1=st.floats(0.005, 0.3), f_real=st.floats(5.0, 4000.0),
       delay=st.floats(0.0, 6.0), seed=st.integers(0, 1000))
def test_modal_response_matches_an_independent_simulation(f1, z1, f_real, delay, seed):
    """Pole pair, real pole, a zero pair, any delay (whole samples and a fraction): the same samples."""
    poles = mode(f1, z1) + [complex(-2 * np.pi * f_real)]
    zeros = mode(1.7 * f1, 0.05)
    stage = Stage("p", Dynamics(zeros=zeros, poles=poles), 1.3, delay * TS)
    u = np.random.default_rng(seed).standard_normal(600)
    want = simulate(stage, u, TS, 0.0, 0, offset_um=0.0)
    got = modal_response(zeros, poles, 1.3, delay * TS, TS, u)
    assert np.max(np.abs(got - want)) <= 1e-9 * max(np.ptp(want), 1e-12)


def test_modal_response_matches_the_direct_form_at_low_order():
    """Where a direct-form filter is well conditioned (3 poles), the project's sensor_tf gives the same samples."""
    from dataclasses import replace

    from scipy.signal import lfilter

    dyn = Dynamics(zeros=[], poles=mode(400.0, 0.05) + [complex(-900.0)])
    u = np.random.default_rng(3).standard_normal(2000)
    b, a = replace(dyn, delay_s=2.0 * TS).sensor_tf(TS)
    want = 0.7 * lfilter(b, a, u)
    got = modal_response(dyn.zeros, dyn.poles, 0.7, 2.0 * TS, TS, u)
    assert np.max(np.abs(got - want)) <= 1e-9 * np.ptp(want)


@pytest.fixture(scope="module")
def twelve_pole_fit():
    stage = six_mode_stage()
    u = periodic_multisine(5000, 20, 0.0, 5000.0, TS, 1)
    y = simulate(stage, u, TS, NOISE_UM, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = fit_broadband(u, y, TS, n_zeros=4, n_poles=12)
    return stage, est


def test_twelve_poles_from_a_multisine_record_recover_every_mode(twelve_pole_fit):
    stage, est = twelve_pole_fit
    assert est.orders == {"zeros": 4, "poles": 12}
    fitted = [m["frequency_hz"] for m in est.modes]
    assert len(fitted) == 6
    for f_true in stage.modes_hz():
        assert min(abs(f - f_true) for f in fitted) <= 0.01 * f_true


def test_twelve_pole_fit_has_the_gain_delay_and_noise_of_the_truth(twelve_pole_fit):
    stage, est = twelve_pole_fit
    assert est.static_gain == pytest.approx(stage.gain, rel=0.01)
    assert abs(est.delay_s - stage.delay_s) <= 0.1 * TS
    assert est.metrics["residual_rms_um"] == pytest.approx(NOISE_UM, rel=0.05)
    assert est.metrics["converged"]
