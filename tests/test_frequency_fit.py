"""fit_frequency_response: recovery of made-up stages from noisy frequency responses, uncertainty, bad input.

Tolerances: the data carry circular complex noise of 3 % RMS relative to the response (a swept-sine or
H1 measurement of a few averages).  The fitted model is compared with the data in the same measure as
the truth (its relative complex error cannot be much larger than the truth's own, which is the noise);
roots, modes and the delay are compared with the truth in units of the standard deviation the fit
states (2 sigma), and with the engineering claims (delay within one sample period of a 10 kHz rig,
a mode's frequency within 1 %).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from piezo_ident.control.imc.robustness import _roots_covariance
from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.dynamics import fit_frequency_response
from piezo_ident.models.dynamics import Dynamics
from tests._dyn_plants import TS, mode_and_slow_pole, noisy_frf, paper_dy, two_mode_stage

F_HZ = np.geomspace(5.0, 5000.0, 300)
GAIN = 1.5
DELAY_S = 3 * TS


@pytest.fixture(scope="module")
def two_mode_fit():
    g0, h = noisy_frf(two_mode_stage(), GAIN, DELAY_S, F_HZ, 0.03, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # no warning of ours or of a third party
        est = fit_frequency_response(F_HZ, h, sample_time_s=TS)
    return est, g0, h


def _matched_modes(est, truth: Dynamics):
    """(fitted mode dict, true frequency Hz, true damping) for each true mode, nearest fitted pole."""
    out = []
    for p in truth.poles:
        if p.imag <= 0:
            continue
        m = min(est.modes, key=lambda m: abs(m["frequency_hz"] - abs(p) / (2 * np.pi)))
        out.append((m, abs(p) / (2 * np.pi), -p.real / abs(p)))
    return out


def test_two_mode_stage_relative_error_in_band_is_at_the_noise(two_mode_fit):
    est, g0, h = two_mode_fit
    band = F_HZ <= 1.5 * 400.0
    fit_err = np.sqrt(np.mean(np.abs(est.frequency_response(F_HZ[band]) / h[band] - 1) ** 2))
    truth_err = np.sqrt(np.mean(np.abs(g0[band] / h[band] - 1) ** 2))
    assert fit_err <= 2.0 * truth_err, (fit_err, truth_err)
    assert est.metrics["relative_error_rms"] <= 2.0 * np.sqrt(np.mean(np.abs(g0 / h - 1) ** 2))


def test_two_mode_stage_order_delay_modes(two_mode_fit):
    est, _, _ = two_mode_fit
    truth = two_mode_stage()
    assert est.orders == {"zeros": 0, "poles": 5}, est.candidates
    assert abs(est.delay_s - DELAY_S) < TS                      # within one sample period
    assert abs(est.delay_s - DELAY_S) <= 2 * est.delay_std_s + 1e-12
    assert abs(est.static_gain - GAIN) <= 2 * est.static_gain_std
    modes = _matched_modes(est, truth)
    assert len(modes) == 2
    for m, f_true, z_true in modes:
        assert abs(m["frequency_hz"] - f_true) <= 2 * m["frequency_std_hz"], (m, f_true)
        assert abs(m["damping"] - z_true) <= 2 * m["damping_std"], (m, z_true)


def test_stated_uncertainties_are_calibrated_over_seeds():
    """Over 16 noise realisations the errors in units of the stated std scatter like a unit normal."""
    truth = two_mode_stage()
    z = []
    for seed in range(16):
        _, h = noisy_frf(truth, GAIN, DELAY_S, F_HZ, 0.03, seed=100 + seed)
        est = fit_frequency_response(F_HZ, h, n_zeros=0, n_poles=5)
        for m, f_true, z_true in _matched_modes(est, truth):
            z += [(m["frequency_hz"] - f_true) / m["frequency_std_hz"], (m["damping"] - z_true) / m["damping_std"]]
        z.append((est.delay_s - DELAY_S) / est.delay_std_s)
    z = np.array(z)
    # 80 normalised errors: their RMS is 1 within about +-0.16 (1 sigma); 0.7..1.4 rejects a factor-1.4 error
    assert 0.7 < np.sqrt(np.mean(z**2)) < 1.4, z
    assert np.mean(np.abs(z) <= 2) >= 0.85


def test_mode_and_slow_pole_default_orders_find_the_mode():
    truth = mode_and_slow_pole()
    _, h = noisy_frf(truth, 2.0, 2 * TS, F_HZ, 0.03, seed=3)
    est = fit_frequency_response(F_HZ, h)
    assert est.orders["zeros"] == 0, est.candidates            # the mode, not zeros shaping the response
    assert len(est.modes) >= 1
    m = min(est.modes, key=lambda m: abs(m["frequency_hz"] - 300.0))
    assert abs(m["frequency_hz"] / 300.0 - 1) < 0.01
    assert abs(m["damping"] - 0.04) <= 2 * m["damping_std"]
    slow = [p for p in est.dynamics.poles if p.imag == 0]
    assert slow and abs(-slow[0].real / (2 * np.pi * 15.0) - 1) < 0.05


def test_non_minimum_phase_zero_of_the_paper_is_recovered():
    truth = paper_dy()
    f = np.geomspace(1.0, 2500.0, 300)
    _, h = noisy_frf(truth, 1.2, 0.0, f, 0.02, seed=4)
    est = fit_frequency_response(f, h, sample_time_s=2e-4)
    assert est.orders == {"zeros": 2, "poles": 2}, est.candidates
    zs = est.uncertainty["zeros_std"]
    for z_true in (-7461.0, 3601.0):
        i = int(np.argmin(np.abs(est.dynamics.zeros - z_true)))
        assert abs(est.dynamics.zeros[i].real - z_true) <= 2 * zs[i][0] + 1e-9, (est.dynamics.zeros, zs)
    assert np.any(est.dynamics.zeros.real > 0)                      # the non-minimum-phase zero stays
    for p_true in (-2328.0, -172.0):
        i = int(np.argmin(np.abs(est.dynamics.poles - p_true)))
        assert abs(est.dynamics.poles[i].real - p_true) <= 2 * est.uncertainty["poles_std"][i][0]
    assert est.delay_s < 2e-4                                       # no delay in the truth: under one sample


def test_low_coherence_points_do_not_spoil_the_fit():
    """Twenty points 10x noisier with coherence 0.2: weighted by coherence the fit stays at the clean noise."""
    truth = two_mode_stage()
    g0, h = noisy_frf(truth, GAIN, DELAY_S, F_HZ, 0.02, seed=5)
    rng = np.random.default_rng(6)
    bad = rng.choice(F_HZ.size, 20, replace=False)
    h = h.copy()
    h[bad] = g0[bad] * (1 + 0.4 * (rng.standard_normal(20) + 1j * rng.standard_normal(20)))
    coh = np.full(F_HZ.size, 0.99)
    coh[bad] = 0.2
    est = fit_frequency_response(F_HZ, h, coherence=coh, n_zeros=0, n_poles=5)
    good = np.setdiff1d(np.arange(F_HZ.size), bad)
    err = np.sqrt(np.mean(np.abs(est.frequency_response(F_HZ[good]) / g0[good] - 1) ** 2))
    assert err < 0.01, err                          # model error well under the 2 % noise of the good points
    assert abs(est.delay_s - DELAY_S) < TS


def test_sampled_response_of_the_rig_is_fitted_with_the_exact_zoh_model():
    """An FRF measured on the 10 kHz rig (ZOH, sensor before input): the continuous delay is recovered."""
    truth = two_mode_stage()
    b, a = truth.sensor_tf(TS)
    b = np.concatenate([np.zeros(3), b])                            # 3 samples of delay
    f = np.geomspace(5.0, 4900.0, 300)
    zinv = np.exp(-2j * np.pi * f * TS)
    g0 = GAIN * np.polyval(b[::-1], zinv) / np.polyval(a[::-1], zinv)
    rng = np.random.default_rng(7)
    h = g0 * (1 + 0.02 * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size)) / np.sqrt(2))
    est = fit_frequency_response(f, h, n_zeros=0, n_poles=5, sample_time_s=TS, sampled=True)
    assert abs(est.delay_s - DELAY_S) < 0.1 * TS
    for m, f_true, _ in _matched_modes(est, truth):
        assert abs(m["frequency_hz"] - f_true) <= 2 * m["frequency_std_hz"]


def test_section_is_a_valid_model_file_section(two_mode_fit):
    est, _, _ = two_mode_fit
    sec = est.section()
    text = json.dumps(sec, allow_nan=False)
    back = Dynamics.from_dict(json.loads(text))
    assert np.isclose(back(0.0), 1.0, rtol=1e-9)
    for key in ("gain", "zeros", "poles", "num", "den", "static_gain", "delay_s", "sample_time", "orders", "metrics",
                "uncertainty", "candidates", "method"):
        assert key in sec
    unc = sec["uncertainty"]
    assert len(unc["poles_std"]) == 5 and len(unc["zeros_std"]) == 0
    assert unc["poorly_determined"] == []
    labels, matrix = _roots_covariance(back)          # what synth-imc reads
    assert len(labels) == 3 + 2 and np.all(np.linalg.eigvalsh(matrix) > -1e-9 * np.max(np.abs(matrix)))
    assert len(sec["candidates"]) >= 2 and any(c["at_noise_level"] for c in sec["candidates"])


def test_forced_orders_are_kept():
    _, h = noisy_frf(two_mode_stage(), GAIN, DELAY_S, F_HZ, 0.03, seed=8)
    est = fit_frequency_response(F_HZ, h, n_zeros=1, n_poles=5)
    assert est.orders == {"zeros": 1, "poles": 5}
    assert len(est.candidates) == 1


@pytest.mark.parametrize("f, h, coh, match", [
    (np.array([1.0, 3.0, 2.0, 4.0]), np.ones(4, complex), None, "strictly increasing"),
    (np.array([1.0, 2.0, 2.0, 4.0]), np.ones(4, complex), None, "strictly increasing"),
    (np.array([0.0, 2.0, 3.0, 4.0]), np.ones(4, complex), None, "positive"),
    (np.array([1.0, 2.0, 3.0, 4.0]), np.ones(4, complex), np.array([0.5, 1.2, 0.9, 0.9]), "0..1"),
    (np.array([1.0, 2.0, 3.0, 4.0]), np.ones(4, complex), np.array([0.5, -0.1, 0.9, 0.9]), "0..1"),
    (np.array([1.0, 2.0, 3.0, 4.0]), np.array([1, np.nan, 1, 1], complex), None, "NaN"),
    (np.array([1.0, 2.0, 3.0]), np.ones(4, complex), None, "3 frequencies but 4"),
])
def test_bad_frequency_responses_are_refused_in_one_sentence(f, h, coh, match):
    with pytest.raises(InputError, match=match):
        fit_frequency_response(f, h, coherence=coh)


def test_too_few_points_for_the_order_is_a_fit_error():
    f = np.geomspace(10, 1000, 8)
    _, h = noisy_frf(two_mode_stage(), GAIN, 0.0, f, 0.01, seed=9)
    with pytest.raises(FitError, match="8 points cannot carry 0 zeros and 6 poles"):
        fit_frequency_response(f, h, n_zeros=0, n_poles=6)


def test_an_order_beyond_what_the_band_shows_is_a_fit_error():
    """Two extra poles asked for a single first-order lag measured up to 100 Hz: they land beyond the band."""
    f = np.geomspace(1.0, 100.0, 200)
    _, h = noisy_frf(Dynamics(zeros=[], poles=[-2 * np.pi * 20.0]), 1.0, 0.0, f, 0.01, seed=10)
    with pytest.raises(FitError, match="cannot carry"):
        fit_frequency_response(f, h, n_zeros=2, n_poles=7)


def test_improper_orders_are_refused():
    _, h = noisy_frf(two_mode_stage(), GAIN, DELAY_S, F_HZ, 0.03, seed=11)
    with pytest.raises(InputError, match="proper"):
        fit_frequency_response(F_HZ, h, n_zeros=3, n_poles=2)
