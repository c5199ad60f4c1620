"""fit_broadband: recovery of made-up stages from PRBS and multisine records, agreement with the FRF fit, bad input.

The records are simulated with the project's own ZOH sensor model (:meth:`Dynamics.sensor_tf`, an
implementation independent of the fitter's sampling) with the input delayed by whole samples, 20 nm
white sensor noise and an output offset, and start with the plant in motion (driven before the record).
Tolerances: roots, modes, gain and delay within 2 of the stated standard deviations (of the difference
when two fits are compared), a mode's frequency within 1 %, the residual at the noise (20 nm).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from piezo_ident.errors import FitError, InputError
from piezo_ident.identify.dynamics import excitation_lines, fit_broadband, fit_frequency_response
from tests._dyn_plants import TS, mode_and_slow_pole, multisine, noisy_frf, paper_dy, prbs, record, two_mode_stage

GAIN = 1.5
N = 100_000
NOISE_UM = 0.02


@pytest.fixture(scope="module")
def two_mode_record_fit():
    u = prbs(N, seed=1)
    u, y = record(two_mode_stage(), GAIN, 3, u, NOISE_UM, seed=2, offset_um=0.3, before_v=prbs(3000, seed=3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # no warning of ours or of a third party
        est = fit_broadband(u, y, TS)
    return est


def _modes_by_frequency(est):
    return sorted(est.modes, key=lambda m: m["frequency_hz"])


def test_two_mode_record_recovers_the_stage(two_mode_record_fit):
    """Six quantities against their stated std: each within 3 sigma (all six within 2 sigma happens for only
    74 % of records; the 2-sigma coverage is tested over many records in the calibration test below)."""
    est = two_mode_record_fit
    assert est.orders == {"zeros": 0, "poles": 5}, est.candidates
    assert abs(est.delay_s - 3 * TS) < TS and abs(est.delay_s - 3 * TS) <= 3 * est.delay_std_s
    assert abs(est.static_gain - GAIN) <= 3 * est.static_gain_std
    assert abs(est.metrics["residual_rms_um"] / NOISE_UM - 1) < 0.02           # 1e5 samples: RMS to ~0.3 %
    assert est.metrics["at_noise_level"]
    assert abs(est.metrics["offset_um"] - 0.3) < 0.01
    for m, (f_true, z_true) in zip(_modes_by_frequency(est), [(400.0, 0.03), (2500.0, 0.02)]):
        assert abs(m["frequency_hz"] - f_true) <= 3 * m["frequency_std_hz"], m
        assert abs(m["damping"] - z_true) <= 3 * m["damping_std"], m


@pytest.mark.slow
def test_stated_uncertainties_are_calibrated_over_records():
    """Eight records (orders given): the errors in units of the stated std scatter like a unit normal."""
    z = []
    for seed in range(8):
        u, y = record(two_mode_stage(), GAIN, 3, prbs(N, seed=10 + seed), NOISE_UM, seed=20 + seed, offset_um=0.3,
                      before_v=prbs(3000, seed=30 + seed))
        est = fit_broadband(u, y, TS, n_zeros=0, n_poles=5)
        z += [(est.delay_s - 3 * TS) / est.delay_std_s, (est.static_gain - GAIN) / est.static_gain_std]
        for m, (f_true, z_true) in zip(_modes_by_frequency(est), [(400.0, 0.03), (2500.0, 0.02)]):
            z += [(m["frequency_hz"] - f_true) / m["frequency_std_hz"], (m["damping"] - z_true) / m["damping_std"]]
    z = np.array(z)
    # 48 normalised errors: RMS 1 within about +-0.2 (2 sigma); 0.7..1.5 rejects a factor-1.5 error
    assert 0.7 < np.sqrt(np.mean(z**2)) < 1.5, z
    assert np.mean(np.abs(z) <= 2) >= 0.85


def test_broadband_and_frequency_response_give_the_same_model(two_mode_record_fit):
    """Within 3 standard deviations of the difference: seven quantities are compared (2 sigma for each would
    flag a correct pair of fits one time in three)."""
    bb = two_mode_record_fit
    f = np.geomspace(5.0, 5000.0, 300)
    _, h = noisy_frf(two_mode_stage(), GAIN, 3 * TS, f, 0.03, seed=1)
    fr = fit_frequency_response(f, h, sample_time_s=TS)
    assert fr.orders == bb.orders
    for a, b in zip(_modes_by_frequency(bb), _modes_by_frequency(fr)):
        assert abs(a["frequency_hz"] - b["frequency_hz"]) <= 3 * np.hypot(a["frequency_std_hz"], b["frequency_std_hz"])
        assert abs(a["damping"] - b["damping"]) <= 3 * np.hypot(a["damping_std"], b["damping_std"])
    assert abs(bb.delay_s - fr.delay_s) <= 3 * np.hypot(bb.delay_std_s, fr.delay_std_s)
    assert abs(bb.static_gain - fr.static_gain) <= 3 * np.hypot(bb.static_gain_std, fr.static_gain_std)
    real_bb = [p for p in bb.dynamics.poles if p.imag == 0][0]
    real_fr = [p for p in fr.dynamics.poles if p.imag == 0][0]
    i_bb = list(bb.dynamics.poles).index(real_bb)
    i_fr = list(fr.dynamics.poles).index(real_fr)
    assert abs(real_bb.real - real_fr.real) <= 3 * np.hypot(bb.uncertainty["poles_std"][i_bb][0],
                                                            fr.uncertainty["poles_std"][i_fr][0])


def test_section_of_a_broadband_fit(two_mode_record_fit):
    sec = two_mode_record_fit.section()
    json.dumps(sec, allow_nan=False)
    assert sec["sample_time"] == TS and sec["orders"] == {"zeros": 0, "poles": 5}
    assert sec["metrics"]["n_samples"] == N and sec["metrics"]["excitation_lines"] > 50
    assert len(sec["uncertainty"]["covariance"]["parameters"]) == 5


@pytest.mark.slow
def test_mode_and_slow_pole_default_orders_find_the_mode():
    truth = mode_and_slow_pole()
    u, y = record(truth, 2.0, 2, prbs(N, seed=4, hold=2), NOISE_UM, seed=5, before_v=prbs(2000, seed=6))
    est = fit_broadband(u, y, TS)
    assert est.orders["zeros"] == 0, est.candidates
    m = min(est.modes, key=lambda m: abs(m["frequency_hz"] - 300.0))
    assert abs(m["frequency_hz"] / 300.0 - 1) < 0.01
    assert abs(m["damping"] - 0.04) <= 2 * m["damping_std"]
    assert abs(est.delay_s - 2 * TS) < TS


def test_non_minimum_phase_zero_of_the_paper_is_recovered():
    """D_y at the paper's 5 kHz, no delay (and the fit told so: with the delay free, half a sample of delay
    and the two zeros above 500 Hz trade off and the zeros' std grows to the size of the zeros)."""
    ts = 2e-4
    truth = paper_dy()
    u, y = record(truth, 1.2, 0, prbs(50_000, seed=7, amplitude_v=2.0), NOISE_UM, seed=8, ts=ts,
                  before_v=prbs(1000, seed=9))
    est = fit_broadband(u, y, ts, n_zeros=2, n_poles=2, max_delay_s=0.0)
    zs, ps = est.uncertainty["zeros_std"], est.uncertainty["poles_std"]
    for z_true in (-7461.0, 3601.0):
        i = int(np.argmin(np.abs(est.dynamics.zeros - z_true)))
        assert abs(est.dynamics.zeros[i].real - z_true) <= 2 * zs[i][0], (est.dynamics.zeros, zs)
        assert zs[i][0] < 0.02 * abs(z_true)
    for p_true in (-2328.0, -172.0):
        i = int(np.argmin(np.abs(est.dynamics.poles - p_true)))
        assert abs(est.dynamics.poles[i].real - p_true) <= 2 * ps[i][0]
    assert est.delay_s == 0.0


def test_a_multisine_record_is_fitted():
    """A multisine of 40 tones (not a PRBS): the mode plus slow pole, orders given."""
    truth = mode_and_slow_pole()
    u = multisine(50_000, np.geomspace(2.0, 3000.0, 40), seed=14, amplitude_v=2.0)
    u, y = record(truth, 2.0, 2, u, NOISE_UM, seed=15, before_v=multisine(1000, [100.0], seed=16))
    est = fit_broadband(u, y, TS, n_zeros=0, n_poles=3)
    m = est.modes[0]
    assert abs(m["frequency_hz"] - 300.0) <= 3 * m["frequency_std_hz"] and abs(m["frequency_hz"] / 300 - 1) < 0.01
    assert abs(est.delay_s - 2 * TS) < TS


def test_excitation_lines_count_tones():
    t = np.arange(20_000) * TS
    assert excitation_lines(np.sin(2 * np.pi * 100 * t), TS) == 1
    assert excitation_lines(multisine(20_000, [50, 200, 700, 1500, 3000]), TS) == 5
    assert excitation_lines(prbs(20_000, seed=0), TS) > 50


def test_a_single_sine_is_not_rich_enough_for_four_poles():
    t = np.arange(20_000) * TS
    u = np.sin(2 * np.pi * 100 * t)
    u, y = record(two_mode_stage(), GAIN, 0, u, NOISE_UM, seed=10)
    with pytest.raises(InputError, match=r"not rich enough for 0 zeros and 4 poles.*at least 3 distinct excited "
                                         r"frequencies.*excites 1"):
        fit_broadband(u, y, TS, n_zeros=0, n_poles=4)


def test_a_multisine_of_three_tones_is_not_rich_enough_for_six_poles():
    u = multisine(20_000, [100, 500, 2000])
    u, y = record(two_mode_stage(), GAIN, 0, u, NOISE_UM, seed=11)
    with pytest.raises(InputError, match="not rich enough"):
        fit_broadband(u, y, TS, n_zeros=0, n_poles=6)


def test_an_order_the_record_cannot_carry_is_a_fit_error():
    u = prbs(200, seed=12)
    u, y = record(two_mode_stage(), GAIN, 0, u, NOISE_UM, seed=13)
    with pytest.raises(FitError, match="cannot carry"):
        fit_broadband(u, y, TS, n_zeros=2, n_poles=8)


@pytest.mark.parametrize("u, y, ts, match", [
    (np.ones(1000), np.ones(1000), TS, "constant"),
    (np.arange(1000.0), np.ones(999), TS, "one length"),
    (np.arange(1000.0), np.r_[np.ones(999), np.nan], TS, "NaN"),
    (np.arange(1000.0), np.ones(1000), 0.0, "sample time"),
    (np.arange(10.0), np.ones(10), TS, "at least 64"),
])
def test_bad_records_are_refused_in_one_sentence(u, y, ts, match):
    with pytest.raises(InputError, match=match):
        fit_broadband(u, y, ts)
