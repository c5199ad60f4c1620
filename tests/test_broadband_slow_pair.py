"""A slow pole/zero pair (creep, a gain rising below the first mode) in a broadband record (issue 21).

Before this, the broadband start spent its real poles on the sampled rig's response near 0.3 times the sample
rate and the refinement, started without the pair, stayed there: K came out as the gain above the pair (true
K / (1 + rise), 9-18 % low) with a residual 1.5 times the noise.  The record: a periodic multisine from its
first line (4 Hz) to 5 kHz at 20 kHz, 2 nm noise, simulated independently of the fit (tests/_broadband_stages.py).
Tolerances: K within 1 % (the pair sits at the lowest lines, where 4 of the record's lines carry it), the
residual within 5 % of the noise (the truth's own residual is the noise), the in-band error of the model
against the truth under 1 % (it was 6.7 % on the five-mode stage), every mode within 1 %.
"""

from __future__ import annotations

import numpy as np

from piezo_ident.identify.dynamics import fit_broadband
from piezo_ident.identify.dynamics.slow_pair import detect_slow_pair
from piezo_ident.models.dynamics import Dynamics
from tests._broadband_stages import TS, periodic_multisine, simulate
from tests._frf_stages import Stage, _creep, mode

NOISE_UM = 0.002
PERIOD = 5000


def _stage(rise: float, f_creep: float) -> Stage:
    cz, cp = _creep(f_creep, rise)
    poles = cp + [r for f, z in [(260.0, 0.01), (900.0, 0.02), (2300.0, 0.03)] for r in mode(f, z)]
    zeros = cz + mode(600.0, 0.02)
    return Stage("creep", Dynamics(zeros=zeros, poles=poles), 2.0, 2.2 * TS)


def _fit(stage: Stage, n: int, **kw):
    u = periodic_multisine(PERIOD, n // PERIOD, 0.0, 5000.0, TS, 3)
    y = simulate(stage, u, TS, NOISE_UM, 5)
    return fit_broadband(u, y, TS, **kw)


def test_a_creep_pair_at_the_lowest_lines_is_found_with_the_given_orders():
    stage = _stage(0.15, 5.0)
    est = _fit(stage, 60_000, n_zeros=3, n_poles=7)
    assert abs(est.static_gain / stage.gain - 1) < 0.01
    assert est.metrics["residual_rms_um"] / NOISE_UM < 1.05
    f = np.arange(1, PERIOD // 2) / (PERIOD * TS)
    f = f[f <= 5000.0]
    assert np.sqrt(np.mean(np.abs(est.frequency_response(f) / stage.response(f) - 1) ** 2)) < 0.01
    fitted = [m["frequency_hz"] for m in est.modes]
    for t in stage.modes_hz():
        assert min(abs(f - t) for f in fitted) / t < 0.01


def test_the_detector_proposes_no_pair_on_a_flat_ratio_and_finds_a_rise():
    rng = np.random.default_rng(0)
    w = 2 * np.pi * np.arange(4.0, 400.0, 4.0)
    coh = np.full(w.size, 0.9999)
    noise = 1 + 0.014 * (rng.standard_normal(w.size) + 1j * rng.standard_normal(w.size)) / np.sqrt(2) * 0.1
    poles = np.array(mode(500.0, 0.02))
    model = np.ones(w.size, dtype=complex)
    assert detect_slow_pair(w, model * noise, coh, model, np.array([]), poles) is None
    wp = 2 * np.pi * 6.0
    pair = (1 + 1j * w / (1.2 * wp)) / (1 + 1j * w / wp) * 1.2
    found = detect_slow_pair(w, pair * noise, coh, model, np.array([]), poles)
    assert found is not None
    assert abs(found[0] / wp - 1) < 0.2 and abs(found[1] / (1.2 * wp) - 1) < 0.2


def test_the_sampled_frequency_response_is_that_of_the_simulated_sections():
    """The sampled rig's response the check compares with (frf_sampled) is the steady response to a sine of the
    broadband fit's modal simulation, whole and fractional delays: to 1e-9."""
    from piezo_ident.identify.dynamics.frf_sampled import SampledModel
    from piezo_ident.identify.dynamics.modal import modal_response
    from piezo_ident.identify.dynamics.rational import RationalForm

    zeros = np.array(mode(700.0, 0.03) + [complex(-2 * np.pi * 30)])
    poles = np.array(mode(400.0, 0.02) + mode(2500.0, 0.03) + [complex(-2 * np.pi * 20)])
    k = np.arange(30_000)
    for delay in (0.0, 1.3 * TS, 2.0 * TS):
        for f_hz in (37.0, 1234.0, 4000.0):
            w = 2 * np.pi * f_hz
            y = modal_response(zeros, poles, 1.7, delay, TS, np.cos(w * k * TS))
            form, theta = RationalForm.from_roots(zeros, poles, 2 * np.pi * 300.0)
            h = SampledModel(np.array([w]), TS).response(form, theta, 1.7, delay)[0]
            want = np.real(h * np.exp(1j * w * k * TS))
            assert np.max(np.abs(y[-4000:] - want[-4000:])) <= 1e-9 * np.max(np.abs(want))


def test_a_noise_free_record_s_tiny_ripple_or_two_lines_propose_no_pair():
    """Coherence exactly 1 (a noise-free simulation): a 1e-5 ripple is below the noise floor taken, and a 0.1 %
    step between lines is below the smallest rise proposed; two lines are too few for a pair and its level."""
    w = 2 * np.pi * np.arange(4.0, 60.0, 4.0)
    poles = np.array(mode(500.0, 0.02))
    model = np.ones(w.size, dtype=complex)
    ripple = 1 + 1e-5 * np.cos(np.arange(w.size))
    assert detect_slow_pair(w, ripple + 0j, np.ones(w.size), model, np.array([]), poles) is None
    small = np.where(w < w[3], 1.001, 1.0) + 0j
    assert detect_slow_pair(w, small, np.ones(w.size), model, np.array([]), poles) is None
    rise = (1 + 1j * w[:2] / 30.0) / (1 + 1j * w[:2] / 25.0)
    assert detect_slow_pair(w[:2], rise, np.ones(2), model[:2], np.array([]), poles) is None


def test_a_welch_line_s_noise_is_that_of_its_segments_averaged():
    """H1 lines whose coherence is that of one of 57 segments: their averaged noise is 7.5 times smaller, so a
    15 % rise that one segment's noise hides is found when the averages are given."""
    rng = np.random.default_rng(1)
    w = 2 * np.pi * np.arange(4.0, 200.0, 4.0)
    poles = np.array(mode(500.0, 0.02))
    model = np.ones(w.size, dtype=complex)
    averages, rel = 57, 0.005
    coh = np.full(w.size, 1.0 / np.sqrt(1.0 + averages * rel**2))
    wp = 2 * np.pi * 10.0
    h = (1 + 1j * w / (1.15 * wp)) / (1 + 1j * w / wp) * 1.15
    h = h * (1 + rel * (rng.standard_normal(w.size) + 1j * rng.standard_normal(w.size)) / np.sqrt(2))
    assert detect_slow_pair(w, h, coh, model, np.array([]), poles) is None
    found = detect_slow_pair(w, h, coh, model, np.array([]), poles, averages=averages)
    assert found is not None and abs(found[0] / wp - 1) < 0.3
