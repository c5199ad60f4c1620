"""The creep fit: known creep weights recovered from simulated holds, drift and wander not taken for creep."""

import numpy as np
import pytest
from scipy.signal import lfilter

from piezo_ident.errors import InputError
from piezo_ident.identify.creep import HoldRecord, fit_creep
from piezo_ident.models.creep import Creep, per_decade

TS = 1e-3
RANGE_UM = 60.0
NOISE_UM = 0.02


def staircase(levels, holds_s, rest_s=2.0):
    parts = [np.zeros(int(rest_s / TS))] + [np.full(int(h / TS), lv) for lv, h in zip(levels, holds_s)]
    return np.concatenate(parts) * RANGE_UM / 2


def fast(levels=(0.6, -0.6, 0.3, 0.0), holds=(30, 30, 20, 18), rest_s=2.0):
    return lfilter([0.0, 0.2], [1.0, -0.8], staircase(levels, holds, rest_s))


def wander(t, rng, rms_um):
    w = sum(np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi)) for p in (1.3, 2.7, 4.1, 6.3, 9.7))
    return w * rms_um / np.std(w)


def record(x, creep=None, drift_um_per_s=0.0, wander_um=0.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(x.size) * TS
    y = creep.simulate(x, TS) if creep is not None else x.copy()
    y = y + drift_um_per_s * t + rng.normal(0.0, NOISE_UM, x.size)
    if wander_um:
        y = y + wander(t, rng, wander_um)
    return HoldRecord("holds", x, y, TS)


@pytest.mark.parametrize("seed", [0, 1])
def test_known_creep_weights_recovered_within_their_uncertainty(seed):
    truth = Creep(np.logspace(-1, 2, 7), [0.004, 0.006, 0.003, 0.007, 0.005, 0.004, 0.006])
    f = fit_creep([record(fast(), truth, drift_um_per_s=0.003, seed=seed)])
    assert f.repeatable, f.conclusion
    err = f.creep.weights - truth.weights
    assert np.all(np.abs(err) <= 4 * f.weights_std + 1e-12), (err, f.weights_std)
    assert abs(f.total - truth.weights.sum()) <= 3 * f.total_std
    assert f.drift_um_per_s["holds"] == pytest.approx(0.003, abs=5e-4)
    assert np.allclose(f.shares, 1.0, atol=0.05)
    assert f.fast_scale == pytest.approx(1.0, abs=1e-3)
    assert f.noise_um == pytest.approx(NOISE_UM, rel=0.1)
    sec = f.to_section()
    assert sec["weights"] == pytest.approx(list(f.creep.weights)) and "drift_um_per_s" in sec


def test_drift_alone_is_drift():
    f = fit_creep([record(fast(), None, drift_um_per_s=0.004)])
    assert not f.repeatable and f.to_section() is None
    assert "no significant creep" in f.conclusion
    assert f.drift_um_per_s["holds"] == pytest.approx(0.004, abs=5e-4)


@pytest.mark.parametrize("with_creep", [False, True])
def test_wander_of_fifteen_noise_deviations_is_not_fitted_as_creep(with_creep):
    # the real hold: 1.5 % of the range about its line, 15x the sensor noise, periods 1-10 s
    x = fast()
    creep = per_decade(0.01) if with_creep else None
    f = fit_creep([record(x, creep, drift_um_per_s=0.002, wander_um=15 * NOISE_UM, seed=3)])
    assert f.wander_um == pytest.approx(15 * NOISE_UM, rel=0.2)
    if not with_creep:
        assert not f.repeatable, f.conclusion
    # whatever it concludes, the uncertainty says how little one record of such holds determines
    assert f.total_std > 0.005
    if f.repeatable:
        assert abs(f.total - creep.weights.sum()) <= 3 * f.total_std


def test_holds_in_one_direction_cannot_tell_creep_from_drift():
    x = fast(levels=(0.3, 0.6, 0.9), holds=(30, 30, 38))
    f = fit_creep([record(x, per_decade(0.01), drift_um_per_s=0.002)])
    assert not f.repeatable
    assert "cannot tell creep from drift" in f.conclusion and "both directions" in f.conclusion


def test_no_rest_before_the_first_step_is_said():
    f = fit_creep([record(fast(rest_s=0.0), per_decade(0.01))])
    assert any("does not rest before its first step" in n for n in f.notes)


def test_slow_lags_a_single_hold_cannot_see_are_named():
    x = fast(levels=(0.6,), holds=(20,))
    f = fit_creep([record(x, per_decade(0.01))], time_constants_s=[0.3, 3.0, 300.0, 3000.0])
    assert 3000.0 in f.unseparable_s and not f.repeatable


def test_bad_records_refused():
    with pytest.raises(InputError, match="at least one record"):
        fit_creep([])
    with pytest.raises(InputError, match="too short"):
        fit_creep([HoldRecord("r", np.zeros(5), np.zeros(5), TS)])
    with pytest.raises(InputError, match="not finite"):
        fit_creep([HoldRecord("r", np.zeros(500), np.full(500, np.nan), TS)])


def test_real_sine_record_has_no_holds_and_is_told_so(REAL_DATA):
    # a real 40 s record of a 1 Hz sine (200 Hz, the output not at rest at its start): no creep claimed, and
    # the conclusion says what to record
    data = np.loadtxt(REAL_DATA / "Model_Vi_Do.dat")
    u, y = data[:, 0], data[:, 4]
    k, c = np.polyfit(u, y, 1)
    f = fit_creep([HoldRecord("Model_Vi_Do.dat", k * u + c, y, 0.005)])
    assert not f.repeatable
    assert "record holds after at least 3 steps in both directions" in f.conclusion
    assert any("does not rest before its first step" in n for n in f.notes)
