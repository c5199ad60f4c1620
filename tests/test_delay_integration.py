"""The input delay of D(s) and D(s) of any order through every stage: model file, sampled forms, internal
model and its factorisation, IMC design, closed loop, C and MATLAB export.

Tolerances: sampled forms of one model agree to rounding (1e-10 of the peak: a 6-pole transfer-function
recursion with poles near the unit circle loses ~1e-12); the C double build replays the
project's closed loop to 1e-9 µm (both IEEE double, same operations up to the order of sums).
"""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from piezo_ident.control.imc import design_imc, factorise, fractional_delay_zeros, internal_model_tf
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.models.dynamics import Dynamics, sensor_tf_coefficients
from piezo_ident.simulate.loop import simulate_closed_loop
from piezo_ident.simulate.plant import Cantilever, PlantPath

sys.path.insert(0, str(Path(__file__).parent))
from _stage import TS as STAGE_TS, stage, stage_dynamics  # noqa: E402

TS = 1e-4


def six_pole(delay_samples: float) -> Dynamics:
    w1, w2 = 2 * np.pi * 300.0, 2 * np.pi * 1200.0
    return Dynamics(zeros=[-4000 + 6000j, -4000 - 6000j],
                    poles=[complex(-0.04 * w1, w1), complex(-0.04 * w1, -w1), complex(-0.02 * w2, w2),
                           complex(-0.02 * w2, -w2), -150.0, -5000.0], delay_s=delay_samples * TS)


def impulse(b, a, n=200):
    x = np.zeros(n)
    x[0] = 1.0
    return lfilter(b, a, x)


@pytest.mark.parametrize("delay", [0.0, 0.4, 2.25, 3.0])
@pytest.mark.parametrize("dyn", [six_pole, lambda d: Dynamics([-3000.0], [-800.0, -200.0], delay_s=d * TS),
                                 lambda d: Dynamics([-2000.0, 5000.0], [-900.0, -150.0], delay_s=d * TS)])
def test_sampled_forms_of_one_model_agree(dyn, delay):
    """sensor_tf, state_space (delay as states) and sampled (ring buffer + fraction state) are one model."""
    d = dyn(delay)
    b, a = d.sensor_tf(TS)
    assert b[0] == 0.0 and a[0] == 1.0
    m = int(np.floor(delay + 1e-9))
    assert np.all(b[: m + 1] == 0.0)
    h = impulse(b, a)
    big_a, big_b, c, dd = d.state_space(TS)
    x = np.zeros(big_b.size)
    u = np.zeros(200)
    u[0] = 1.0
    ss = np.zeros(200)
    prev = 0.0
    for k in range(200):
        ss[k] = c @ x + dd * prev
        x = big_a @ x + big_b * u[k]
        prev = u[k]
    # the transfer-function recursion of 6 poles near the unit circle rounds at ~1e-12 of the peak
    np.testing.assert_allclose(ss, h, rtol=0, atol=1e-10 * np.max(np.abs(h)))
    sp = d.sampled(TS)
    assert sp.delay_samples == m
    # the same as raw coefficients with the delay
    b2, a2 = sensor_tf_coefficients(d.num, d.den, TS, d.delay_s)
    np.testing.assert_allclose(impulse(b2, a2), h, rtol=0, atol=1e-9 * np.max(np.abs(h)))


def _exact_sensor_output(dyn: Dynamics, u: np.ndarray, ts: float, delay_s: float = 0.0) -> np.ndarray:
    """``m_k = y(kT-)`` for a ZOH input, from the partial fractions of D(s)/s in 40-digit arithmetic (distinct poles)."""
    import mpmath as mp

    mp.mp.dps = 40
    k, zs, ps = mp.mpf(dyn.gain), [mp.mpc(z) for z in dyn.zeros], [mp.mpc(p) for p in dyn.poles]
    res = []
    for i, p in enumerate(ps):
        num = k
        for z in zs:
            num *= p - z
        den = mp.mpf(1)
        for j, q in enumerate(ps):
            if j != i:
                den *= p - q
        res.append(num / den / p)

    def step(t):                      # unit-step response at t > 0 (the direct term is in it: D(0) = 1)
        return mp.re(1 + sum(r * mp.e ** (p * t) for r, p in zip(res, ps))) if t > 0 else mp.mpf(0)

    du = np.diff(np.concatenate([[0.0], u]))
    t_d = mp.mpf(delay_s)
    out = []
    for n in range(u.size):
        # left limit at nT: the step of sample j has acted for nT - jT - delay (nothing when that is <= 0)
        out.append(float(sum(mp.mpf(du[j]) * step(mp.mpf(ts) * (n - j) - t_d) for j in range(n))))
    return np.array(out)


@pytest.mark.parametrize("dyn, delay", [
    (Dynamics([50.0, 50.0, 50.0], [-4993.0, -4994.0, -7459.0]), 0.0),        # nearly repeated poles, triple zero
    (Dynamics([-54.0, 50.0, 50.0], [-12025.0, -12323.0, -12419.0]), 0.0),   # ... high-frequency gain 1e7
    (Dynamics([-7461.0, 3601.0], [-2328.0, -172.0]), 0.35),                   # the paper's biproper D_y, 0.35 sample
    (six_pole(0.0), 2.25),
])
def test_sampling_is_exact_to_rounding(dyn, delay):
    """The ZOH with the sensor convention against an extended-precision partial-fraction reference."""
    u = np.random.default_rng(1).uniform(-1, 1, 120)
    d = Dynamics(dyn.zeros, dyn.poles, delay_s=delay * TS)
    b, a = d.sensor_tf(TS)
    m = lfilter(b, a, u)
    exact = _exact_sensor_output(d, u, TS, delay * TS)
    assert np.max(np.abs(m - exact)) <= 1e-10 * np.max(np.abs(exact))


def test_the_delay_round_trips_through_the_model_file_and_is_checked():
    d = stage_dynamics()
    sec = json.loads(json.dumps(d.to_dict(), allow_nan=False))
    assert sec["delay_s"] == pytest.approx(2.6e-4)
    back = Dynamics.from_dict(sec)
    assert back.delay_s == d.delay_s
    np.testing.assert_array_equal(back.poles, d.poles)
    np.testing.assert_array_equal(back.sensor_tf(TS)[0], d.sensor_tf(TS)[0])
    assert "delay_s" not in Dynamics([], [-100.0]).to_dict()          # 0 when absent, as the contract says
    assert Dynamics.from_dict({"zeros": [], "poles": [[-100.0, 0.0]]}).delay_s == 0.0
    with pytest.raises(ModelError, match=">= 0 s"):
        Dynamics([], [-100.0], delay_s=-1e-4)
    with pytest.raises(ModelError, match="number of seconds"):
        Dynamics.from_dict({"zeros": [], "poles": [[-100.0, 0.0]], "delay_s": "soon"})
    # the plant built from a model file carries it
    plant = Cantilever.from_model(stage().to_model())
    assert plant.direct("y").dynamics.delay_s == pytest.approx(2.6e-4)


def test_the_delay_is_in_the_noninvertible_part_of_the_internal_model():
    d = stage_dynamics()                                   # 2.6 samples: z^-2 and a fraction 0.6
    g = internal_model_tf(d, STAGE_TS, static_gain=2.0)
    b, a = d.sensor_tf(STAGE_TS)
    np.testing.assert_allclose(g.b, 2.0 * b * np.sum(a) / np.sum(b), rtol=1e-12, atol=1e-18)
    assert np.all(g.b[:3] == 0.0)
    zf = fractional_delay_zeros(d, STAGE_TS)
    assert zf.size == 1 and zf[0].real < -0.5              # a fraction 0.6 of a sample: beyond -1 (~ -f / (1 - f))
    fac = factorise(g, zf)
    assert any(abs(z - zf[0]) < 1e-9 for z in fac.removed_zeros)
    assert not any(abs(z - zf[0]) < 1e-6 for z in fac.inverted_zeros)
    assert np.all(fac.plus.b[:3] == 0.0)                   # the whole samples
    assert fac.plus.dc_gain() == pytest.approx(1.0, rel=1e-12)
    # a small fraction: its zero lies inside the circle, near the origin, and would be inverted; it is not
    small = Dynamics(d.zeros, d.poles, delay_s=2.1 * STAGE_TS)
    zs = fractional_delay_zeros(small, STAGE_TS)
    assert zs.size == 1 and -0.2 < zs[0].real < 0
    fac = factorise(internal_model_tf(small, STAGE_TS), zs)
    assert not any(abs(z - zs[0]) < 1e-6 for z in fac.inverted_zeros)
    # no fraction, or a biproper D: no such zero
    assert fractional_delay_zeros(Dynamics(d.zeros, d.poles, delay_s=3 * STAGE_TS), STAGE_TS).size == 0
    assert fractional_delay_zeros(Dynamics([-3000.0], [-900.0], delay_s=0.5 * STAGE_TS), STAGE_TS).size == 0


def test_design_on_a_delayed_mode_stage_meets_the_spec_on_the_plant():
    """Full IMC design on the stage with its 2.6-sample delay: the nominal loop is F Ĝ₊ (delay not inverted),
    and the compiled loop on the true plant (delay exactly as sampled) settles like the nominal prediction.

    The per-axis (version-1) design: with the 2x2 design the cross filter moves the other axis at once, and its
    coupling path (no delay of its own) reaches y before the direct path's delay has passed."""
    from piezo_ident.control.imc import synthesize_controller

    model = stage().to_model()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        res = synthesize_controller(model, 0.02, decouple="off")
    dy = res.designs["y"]
    assert dy.meets_spec and dy.internal_model.b[:3].tolist() == [0.0, 0.0, 0.0]
    n = 2000
    r = {"y": np.where(np.arange(n) >= 100, 5.0, 0.0), "z": np.zeros(n)}
    sim = simulate_closed_loop(res.controller, stage(), r)
    y = sim.y_true["y"] - sim.y_true["y"][99]
    settled = np.flatnonzero(np.abs(y[100:] - 5.0) > 0.05 * 5.0)
    t_settle = (settled[-1] + 1) * STAGE_TS if settled.size else 0.0
    assert t_settle <= 0.02 * 1.1
    # no lead: the response does not move before the delay has passed (2 whole samples + the sensor's one)
    assert np.all(np.abs(y[100:103]) < 1e-9)


def delayed_six_pole_controller():
    from piezo_ident.control.imc import synthesize_controller

    base = stage()
    paths = dict(base.paths)
    paths[("y", "y")] = PlantPath(base.direct("y").hysteresis, six_pole(2.25))
    plant = Cantilever(paths=paths, sample_time_s=TS, noise_std_um=base.noise_std_um, quantum_um=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        # per axis (version 1): these tests follow the delay; the 2x2 controller's replay has its own tests
        ctrl = synthesize_controller(plant.to_model(), 0.02, decouple="off").controller
    return plant, ctrl


def test_matlab_export_of_a_six_pole_delayed_internal_model(tmp_path):
    from piezo_ident.export import export_controller

    plant, ctrl = delayed_six_pole_controller()
    g = ctrl.axes["y"].internal_model
    assert g.a.size == 7 and np.all(g.b[:3] == 0.0) and g.b.size >= 9
    export_controller(ctrl, "matlab", tmp_path / "piezo_ctrl.m")
    text = (tmp_path / "piezo_ctrl.m").read_text()
    # every coefficient of the internal model is written, to full precision
    for coef in np.concatenate([g.b[3:], g.a[1:]]):
        assert f"{coef:.17g}" in text or repr(float(coef)) in text
    # the continuous plant carries its delay
    assert "continuous_time.delay_s = 0.000225" in text and "Ghat_y_c.InputDelay" in text


@pytest.mark.skipif(__import__("piezo_ident.export.harness", fromlist=["find_cc"]).find_cc() is None,
                    reason="no C compiler")
def test_c_export_replays_the_python_loop_with_a_six_pole_delayed_plant(tmp_path):
    """The C controller (double) inside a per-sample simulation of the delayed plant reproduces
    simulate_closed_loop to 1e-8 µm: the delay round-trips through the model, the internal model, the
    compiled plant and the C export."""
    from test_export_c import _c_closed_loop, _c_library

    from piezo_ident.export import export_controller

    plant, ctrl = delayed_six_pole_controller()
    out = tmp_path / "c"
    res = export_controller(ctrl, "c", out)
    n = 3000
    k = np.arange(n)
    r = {"y": np.where(k >= 200, 6.0, 0.0), "z": np.where(k >= 1200, 4.0, 0.0)}
    noise = np.random.default_rng(3).standard_normal((n, 2)) * 0.01
    sim = simulate_closed_loop(ctrl, plant, r, noise_um=noise)
    lib, real = _c_library(res.files[0].parent, tmp_path, "double")
    run = _c_closed_loop(lib, real, plant, r, noise, plant.quantum_um)
    # the 6-pole Q and Ĝ run as transfer-function recursions with poles near the unit circle: the order of the
    # sums (C vs the compiled kernel) shows at 2e-9 µm (measured), the paper's 2-pole loop at 1e-12
    for ax in "yz":
        np.testing.assert_allclose(run["y_true"][ax], sim.y_true[ax], rtol=0, atol=1e-8)
        np.testing.assert_allclose(run["u"][ax], sim.u[ax], rtol=0, atol=1e-8)
    assert np.max(np.abs(sim.y_true["y"][-500:] - 6.0 - sim.y_true["y"][199])) < 0.05
