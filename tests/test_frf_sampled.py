"""Issue 21: a frequency response measured on the sampled rig, fitted up to 24 poles (identify/dynamics/frf_sampled.py).

The stages (``tests/_frf_stages.py``: 2-6 modes, antiresonances, a creep pole/zero pair lifting the gain by
10-20 % below 10 Hz, a delay of 60-230 µs) measured on a rig sampling at 10 or 20 kHz, the response computed
exactly under the ZOH (sensor read before the new input) from the project's sampled state space, from 1 Hz to
98 % of the Nyquist frequency, 2 % relative complex noise.  Tolerances, as for the continuous fits
(tests/test_frf_stages.py): the in-band error of the fit within 1.2 times the truth's own (the noise floor),
every mode within 1 % in frequency, K within 1 % (the noise averages over a thousand points and more; the creep
pair sits inside the band), the delay within 20 µs plus two of its standard deviations.  The model itself: the
partial fractions agree with the state space to 1e-9 (rounding, where a porting slip shows as 1e-4 or worse),
and with the polynomial form of models/sampling.py where that one is exact (a few poles).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.identify.dynamics import fit_frequency_response
from piezo_ident.identify.dynamics.frf_sampled import SampledModel, partial_fractions
from piezo_ident.identify.dynamics.rational import RationalForm
from piezo_ident.models.dynamics import Dynamics
from tests._frf_stages import (Stage, _creep, in_band_error, matched_mode_errors, measure_sampled, mode,
                               polynomial_response, sampled_response, stages)

STAGES = {s.name: s for s in stages()}


def _form(stage: Stage) -> tuple[RationalForm, np.ndarray]:
    return RationalForm.from_roots(stage.dynamics.zeros, stage.dynamics.poles, 2 * np.pi * 300.0)


def _model_response(est, f, ts) -> np.ndarray:
    form, theta = RationalForm.from_roots(est.dynamics.zeros, est.dynamics.poles, 2 * np.pi * 300.0)
    return SampledModel(2 * np.pi * np.asarray(f), ts).response(form, theta, est.static_gain, est.delay_s)


def nine_mode_stage() -> Stage:
    """19 poles and 9 zeros: nine modes from 110 Hz to 3.8 kHz, four antiresonances, creep, 90 µs."""
    modes = [(110, 0.01), (260, 0.012), (480, 0.015), (730, 0.01), (1050, 0.02), (1500, 0.015), (2100, 0.02),
             (2900, 0.025), (3800, 0.02)]
    anti = [(230, 0.015), (900, 0.02), (1800, 0.02), (3300, 0.02)]
    cz, cp = _creep(2.0, 0.15)
    dyn = Dynamics(zeros=cz + [r for f, z in anti for r in mode(f, z)], poles=cp + [r for f, z in modes for r in mode(f, z)])
    return Stage("9 modes", dyn, 1.7, 90e-6)


@pytest.mark.parametrize("ts", [5e-5, 1e-4])
@pytest.mark.parametrize("name", ["2 modes", "6 modes"])
def test_partial_fractions_are_the_sampled_state_space(name, ts):
    stage = STAGES[name]
    f = np.geomspace(1.0, 0.5 / ts, 500)
    form, theta = _form(stage)
    g = SampledModel(2 * np.pi * f, ts).response(form, theta, stage.gain, stage.delay_s)
    np.testing.assert_allclose(g, sampled_response(stage, f, ts), rtol=1e-9, atol=0)


def test_partial_fractions_hold_at_19_poles():
    stage = nine_mode_stage()
    ts = 5e-5
    f = np.geomspace(1.0, 0.5 / ts, 500)
    form, theta = _form(stage)
    g = SampledModel(2 * np.pi * f, ts).response(form, theta, stage.gain, stage.delay_s)
    truth = sampled_response(stage, f, ts)
    above = np.abs(truth) > 1e-6 * stage.gain        # where the state space itself keeps its digits
    np.testing.assert_allclose(g[above], truth[above], rtol=1e-9, atol=0)


@settings(max_examples=60, deadline=None)
@given(n_poles=st.integers(1, 4), zeros_frac=st.floats(0.0, 1.0), delay_samples=st.floats(0.0, 4.0),
       whole=st.booleans(), seed=st.integers(0, 2**31 - 1))
def test_partial_fractions_are_the_polynomial_form_at_few_poles(n_poles, zeros_frac, delay_samples, whole, seed):
    """The ZOH of models/sampling.py (polynomials, exact to rounding at a few well separated poles)."""
    ts = 1e-4
    rng = np.random.default_rng(seed)
    omega = 2 * np.pi * np.geomspace(5.0, 0.5 / ts, 100)
    n_zeros = int(round(zeros_frac * n_poles))
    form = RationalForm(n_zeros, n_poles, 2 * np.pi * 500.0, zero_scales=rng.uniform(2e3, 3e4, (n_zeros + 1) // 2))
    theta = rng.normal(scale=0.7, size=form.size)
    for q in range(form.n_pq):
        theta[2 * q + 1] = rng.uniform(np.log(3e-3), np.log(0.7))     # complex pairs, no repeated poles
    delay_s = (np.floor(delay_samples) if whole else delay_samples) * ts
    g = SampledModel(omega, ts).response(form, theta, 1.3, delay_s)
    ref = polynomial_response(form, theta, 1.3, delay_s, omega, ts)
    np.testing.assert_allclose(g, ref, rtol=1e-8, atol=1e-12 * np.max(np.abs(ref)))


@pytest.mark.parametrize("case", ["critically damped pair", "two equal pairs", "real pole on a critical pair"])
def test_repeated_poles_are_split_not_nan(case):
    """A pair at exactly zeta = 1 (what a start at the critical damping gives) or two equal factors: the
    response is finite and the polynomial form's to 1e-5 for a double pole (measured: 3e-7 for the pair, 1.2e-6
    for two pairs; the split moves a pole by 1.5e-8 relative, the high-frequency roll-off amplifies the relative
    error) and to 1e-2 for a triple one (measured 1.1e-3; split by 6e-6): far below a measurement's noise for
    what is only ever a start.  The Jacobian is the response's slope (it was 1e11 times off)."""
    ts = 1e-4
    omega = 2 * np.pi * np.geomspace(2.0, 0.5 / ts, 120)
    pair = [np.log(0.6), 0.0]                                   # wn = 0.6 * 500 Hz * 2 pi, zeta = 1
    if case == "critically damped pair":
        form, theta = RationalForm(1, 2, 2 * np.pi * 500.0), np.array(pair + [0.3])
    elif case == "two equal pairs":
        form, theta = RationalForm(0, 4, 2 * np.pi * 500.0), np.array([0.2, np.log(0.05)] * 2)
    else:
        form, theta = RationalForm(0, 3, 2 * np.pi * 500.0), np.array(pair + [np.log(0.6)])
    poles, res, _ = partial_fractions(form, theta)
    assert np.all(np.isfinite(res)) and len(set(poles.tolist())) == poles.size
    sm = SampledModel(omega, ts)
    g = sm.response(form, theta, 1.3, 0.4 * ts)
    ref = polynomial_response(form, theta, 1.3, 0.4 * ts, omega, ts)
    tol = 1e-2 if case.startswith("real pole") else 1e-5
    np.testing.assert_allclose(g, ref, rtol=tol, atol=1e-3 * tol * np.max(np.abs(ref)))
    # at an exact repeat the split response itself is exact only to 1e-6 (1e-3 for the triple pole), so any
    # difference of it, the reference's too, is good to about a thousand times that
    _assert_jacobian_is_the_response_s_slope(sm, form, theta, tol=0.1 if case.startswith("real pole") else 1e-2)


def _assert_jacobian_is_the_response_s_slope(sm, form, theta, tol=1e-5):
    """Every parameter's column against Richardson's extrapolation of central differences of the response (steps
    2e-3 and 1e-3: an error of the step's fourth power, independent of the Jacobian's own step)."""
    _, jac = sm.jacobian(form, theta, 1.3, 0.4e-4)
    assert np.all(np.isfinite(jac))

    def central(k, step):
        up, down = theta.copy(), theta.copy()
        up[k] += step
        down[k] -= step
        return (sm.response(form, up, 1.3, 0.4e-4) - sm.response(form, down, 1.3, 0.4e-4)) / (2 * step)

    for k in range(theta.size):
        ref = (4 * central(k, 1e-3) - central(k, 2e-3)) / 3
        err = np.max(np.abs(jac[:, k] - ref)) / np.max(np.abs(ref))
        assert err < tol, (k, err)


@pytest.mark.parametrize("zeta_offset", [1e-4, -1e-4, 1e-3, -3e-3, 2e-2])
def test_the_jacobian_near_a_critically_damped_pair(zeta_offset):
    """Two real poles a few % apart (a pair near zeta = 1): the map to the residues is too steep to difference
    there (its columns were 40 % off at a 3 % gap); the response's own slope is taken instead."""
    ts = 1e-4
    sm = SampledModel(2 * np.pi * np.geomspace(2.0, 0.5 / ts, 120), ts)
    _assert_jacobian_is_the_response_s_slope(sm, RationalForm(1, 2, 2 * np.pi * 500.0),
                                             np.array([np.log(0.6), np.log1p(zeta_offset), 0.3]))


def test_residues_rebuild_d_of_s():
    stage = STAGES["5 modes"]
    form, theta = _form(stage)
    p, r, d = partial_fractions(form, theta)
    s = 2j * np.pi * np.geomspace(1.0, 1e4, 50)
    np.testing.assert_allclose(d + np.sum(r[None, :] / (s[:, None] - p[None, :]), axis=1), stage.dynamics(s),
                               rtol=1e-10)
    assert d == 0


def test_the_jacobian_is_the_central_differences():
    stage = STAGES["4 modes"]
    ts = 1e-4
    form, theta = _form(stage)
    rng = np.random.default_rng(4)
    theta = theta + 0.01 * rng.normal(size=theta.size)
    sm = SampledModel(2 * np.pi * np.geomspace(1.0, 0.5 / ts, 300), ts)
    x = np.concatenate([theta, [stage.gain, stage.delay_s]])
    _, jac = sm.jacobian(form, theta, stage.gain, stage.delay_s)
    _assert_central_differences(sm, form, x, jac, range(x.size), delay_step=1e-3 * ts)


def _assert_central_differences(sm, form, x, jac, columns, delay_step) -> None:
    """Each column of ``jac`` against central differences of the response, to 1e-6 of its norm."""
    for k in columns:
        step = delay_step if k == x.size - 1 else 1e-6 * max(abs(x[k]), 1.0)
        up, down = x.copy(), x.copy()
        up[k] += step
        down[k] -= step
        num = (sm.response(form, up[:-2], up[-2], up[-1]) - sm.response(form, down[:-2], down[-2], down[-1])) / (
            2 * step)
        assert np.linalg.norm(num - jac[:, k]) <= 1e-6 * np.linalg.norm(jac[:, k]), k


@pytest.mark.parametrize("n_zeros, n_poles, delay_samples", [(3, 3, 1.4), (4, 4, 0.0), (1, 2, 2.7)])
def test_the_jacobian_with_a_direct_term(n_zeros, n_poles, delay_samples):
    """As many zeros as poles (D has a direct term, whose coefficient is the zeros' leading one), and few poles."""
    ts = 1e-4
    rng = np.random.default_rng(n_zeros + 10 * n_poles)
    form = RationalForm(n_zeros, n_poles, 2 * np.pi * 500.0, zero_scales=rng.uniform(2e3, 3e4, (n_zeros + 1) // 2))
    theta = rng.normal(scale=0.7, size=form.size)
    for q in range(form.n_pq):
        theta[2 * q + 1] = rng.uniform(np.log(3e-3), np.log(0.7))
    sm = SampledModel(2 * np.pi * np.geomspace(5.0, 0.5 / ts, 200), ts)
    x = np.concatenate([theta, [1.3, delay_samples * ts]])
    _, jac = sm.jacobian(form, theta, 1.3, x[-1])
    # the delay's column left out: a whole sample is a kink for d != 0
    _assert_central_differences(sm, form, x, jac, range(x.size - 1), delay_step=None)


def _fit(f, h, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = fit_frequency_response(f, h, sampled=True, **kw)
    return est, [w for w in caught if issubclass(w.category, PiezoIdentWarning)]


def _check_recovery(stage, est, f, g0, h, ts):
    floor = in_band_error(g0, h)
    err = in_band_error(_model_response(est, f, ts), h)
    assert err <= 1.2 * floor, (err, floor, est.orders)
    assert est.metrics["in_band_error"] == pytest.approx(err, rel=1e-6)
    assert max(matched_mode_errors(est, stage)) <= 0.01, (est.modes, stage.modes_hz())
    k_true = float(stage.gain * stage.dynamics(np.array([0j]))[0].real)
    assert abs(est.static_gain / k_true - 1) <= 0.01, (est.static_gain, k_true)
    assert abs(est.delay_s - stage.delay_s) <= 20e-6 + 2 * est.delay_std_s


@pytest.mark.parametrize("name, ts", [("2 modes", 5e-5), ("6 modes", 5e-5), ("6 modes", 1e-4)])
def test_sampled_stage_recovered_at_the_orders_of_the_data(name, ts):
    """13 poles for six modes; at 10 kHz the 4.1 kHz mode lies above the search's band (0.3 fs): found on the
    exact model."""
    stage = STAGES[name]
    f, g0, h = measure_sampled(stage, 0.02, seed=3, sample_time_s=ts, n_points=1000)
    est, caught = _fit(f, h, sample_time_s=ts)
    _check_recovery(stage, est, f, g0, h, ts)
    assert est.orders["poles"] == len(stage.dynamics.poles), est.orders
    assert est.metrics["weighting"] == "relative"
    assert not caught, [str(w.message) for w in caught]
    assert "sampled exactly" in est.method


@pytest.mark.slow
@pytest.mark.parametrize("ts", [5e-5, 1e-4])
@pytest.mark.parametrize("name", list(STAGES))
def test_sampled_stage_recovered_from_4000_points(name, ts):
    stage = STAGES[name]
    f, g0, h = measure_sampled(stage, 0.02, seed=1, sample_time_s=ts)
    est, _ = _fit(f, h, sample_time_s=ts)
    _check_recovery(stage, est, f, g0, h, ts)


@pytest.mark.slow
def test_nineteen_poles_recovered():
    stage = nine_mode_stage()
    ts = 5e-5
    f, g0, h = measure_sampled(stage, 0.02, seed=5, sample_time_s=ts)
    est, caught = _fit(f, h, sample_time_s=ts)
    _check_recovery(stage, est, f, g0, h, ts)
    assert est.orders["poles"] == 19, est.orders
    # what may be said: the optimiser stopping at the precision of the 19-pole partial fractions (frf_refine.
    # _at_precision), the model already at the noise floor above
    assert all("before converging" in str(w.message) for w in caught), [str(w.message) for w in caught]


def test_coherence_weighting_and_a_band_on_the_sampled_rig():
    stage = STAGES["3 modes"]
    ts = 5e-5
    f, g0, h = measure_sampled(stage, 0.02, seed=2, sample_time_s=ts, n_points=800)
    coh = np.full(f.size, 0.999)
    est, _ = _fit(f, h, sample_time_s=ts, coherence=coh, band_hz=(1.0, 4000.0))
    band = f <= 4000.0
    assert est.metrics["weighting"] == "coherence" and est.metrics["n_points"] == int(np.count_nonzero(band))
    _check_recovery(stage, est, f[band], g0[band], h[band], ts)


def test_absolute_weighting_is_refused_on_the_sampled_rig():
    stage = STAGES["2 modes"]
    f, _, h = measure_sampled(stage, 0.02, seed=2, sample_time_s=1e-4, n_points=200)
    with pytest.raises(InputError, match="relative or coherence"):
        fit_frequency_response(f, h, sample_time_s=1e-4, sampled=True, weighting="absolute")


@pytest.mark.parametrize("seed", [1, 7, 9, 11])
@pytest.mark.parametrize("poles_hz", [[200.0], [120.0, 1500.0]])
def test_a_first_or_second_order_rig_gets_its_own_order_and_no_delay(seed, poles_hz):
    """One or two real poles on a 10 kHz rig, 1 % noise: no zero, no delay.  A real zero near the band's top (or
    a damped zero pair with a damped pole pair beyond it) and half a sample of delay reproduce such a response
    to the noise as well; the exact model's BIC must be asked whether they are needed (these seeds once kept
    them: 9 of 24 fits)."""
    ts = 1e-4
    dyn = Dynamics(zeros=[], poles=[-2 * np.pi * p for p in poles_hz])
    f = np.geomspace(5.0, 0.98 * 0.5 / ts, 300)
    b, a = dyn.sensor_tf(ts)
    z = np.exp(-2j * np.pi * f * ts)
    h = 1.2 * np.polyval(b[::-1], z) / np.polyval(a[::-1], z)
    rng = np.random.default_rng(seed)
    h = h * (1 + 0.01 * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size)) / np.sqrt(2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        est = fit_frequency_response(f, h, sample_time_s=ts, sampled=True)
    assert est.dynamics.zeros.size == 0 and est.dynamics.poles.size == len(poles_hz)
    assert est.delay_s < 0.05 * ts
    np.testing.assert_allclose(np.sort(-est.dynamics.poles.real), 2 * np.pi * np.sort(poles_hz), rtol=0.02)
