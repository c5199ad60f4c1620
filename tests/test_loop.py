"""The compiled closed loop against an independent plain-Python loop, Controller.replay and the plant simulator."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.control.controller import AxisController, Controller
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.errors import InputError, ModelError
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.loop import rest_voltage, simulate_closed_loop
from piezo_ident.simulate.plant import Cantilever, PlantPath, paper_cantilever

sys.path.insert(0, str(Path(__file__).parent))
from _loop_reference import reference_loop, reference_loop_fine  # noqa: E402

TS = 2e-4


def awkward_plant() -> Cantilever:
    """The paper's plant with every feature the kernel must honour: offsets, initial states, delays,
    a complex pole pair, a first-order path, a biproper path, coupling both ways."""
    base = paper_cantilever()
    hy = base.direct("y").hysteresis
    hy = PIModel(hy.radii, hy.weights, offset=0.3, initial_state=np.linspace(0.2, -0.4, hy.n_operators),
                 delay_samples=0)
    hz = base.direct("z").hysteresis
    hz = PIModel(hz.radii, hz.weights, offset=-0.2, initial_state=np.linspace(-0.1, 0.3, hz.n_operators),
                 delay_samples=3)
    c_yz = PIModel([0.0, 1.5], [0.05, 0.01], delay_samples=2)
    c_zy = PIModel([0.0, 2.0, 4.0], [0.08, 0.02, 0.01], initial_state=[0.1, 0.0, -0.2])
    d_osc = Dynamics(zeros=[], poles=[[-800.0, 2500.0], [-800.0, -2500.0]])
    d_first = Dynamics(zeros=[], poles=[-300.0])
    return Cantilever(paths={("y", "y"): PlantPath(hy, base.direct("y").dynamics),
                             ("z", "z"): PlantPath(hz, d_osc),
                             ("y", "z"): PlantPath(c_yz, d_first),
                             ("z", "y"): PlantPath(c_zy, base.paths[("z", "y")].dynamics)},
                      sample_time_s=TS, noise_std_um={"y": 0.03, "z": 0.01}, quantum_um=0.01,
                      voltage_limits_v=(-8.0, 9.0))


def hand_controller(plant: Cantilever, tau_s: float = 0.004, limits=(-10.0, 10.0)) -> Controller:
    """A hand-made IMC: the exact compensator, Ĝ = sampled D, a second-order Q (more taps than the paper's)."""
    alpha = float(np.exp(-TS / tau_s))
    # F^2 with unit DC gain: (1-alpha)^2 / (1 - alpha z^-1)^2
    q = DiscreteTF([(1 - alpha) ** 2 * 0.7, (1 - alpha) ** 2 * 0.3], [1.0, -2 * alpha, alpha ** 2])
    axes = {}
    for ax in ("y", "z"):
        path = plant.direct(ax)
        b, a = path.dynamics.sensor_tf(TS)
        h = path.hysteresis
        comp = PIModel(h.radii, h.weights, h.offset, h.initial_state).inverse()
        axes[ax] = AxisController(comp, limits, q, DiscreteTF(b, a))
    return Controller(TS, axes)


def signals(n: int, rng: np.random.Generator):
    r = np.zeros((n, 2))
    for k0 in range(0, n, max(n // 6, 1)):
        r[k0:, 0] = rng.uniform(-5, 30)
        r[k0:, 1] = rng.uniform(-5, 30)
    d = np.zeros((n, 2))
    d[n // 2:, 0] = 1.5
    d[2 * n // 3:, 1] = -0.7
    noise = rng.standard_normal((n, 2)) * [0.03, 0.01]
    return r, d, noise


def stack(sig: dict) -> np.ndarray:
    return np.stack([sig["y"], sig["z"]], axis=1)


@pytest.mark.parametrize("quantum, limits", [(0.0, None), (0.01, None),
                                             (0.01, {"y": (-8.0, 6.0), "z": (-6.0, 7.5)})])
def test_kernel_matches_independent_python_loop(quantum, limits):
    plant = awkward_plant()
    # controller limits wider than the plant's: both clips are exercised (references up to 30 µm saturate);
    # with ``limits`` each axis has its own amplifier
    ctrl = hand_controller(plant, limits=(-12.0, 12.0))
    rng = np.random.default_rng(1)
    n = 1500
    r, d, noise = signals(n, rng)
    plant = Cantilever(paths=plant.paths, sample_time_s=TS, noise_std_um=plant.noise_std_um, quantum_um=quantum,
                       voltage_limits_v=limits or plant.voltage_limits_v)
    res = simulate_closed_loop(ctrl, plant, r, disturbance=d, noise_um=noise)
    ref = reference_loop(plant, ctrl, r, d, noise, quantum)
    u = stack(res.u)
    assert np.any(u >= 12.0) or np.any(u <= -12.0), "the test must reach the controller's limits"
    assert np.any(u > 9.0), "the test must reach the plant's limits"
    if limits:
        for i, ax in enumerate(plant.axes):
            lo, hi = limits[ax]
            assert np.any((u[:, i] > hi) | (u[:, i] < lo)), f"the test must reach the plant's limits on {ax}"
    for name in ("m", "y_true", "v", "u", "yhat", "e"):
        np.testing.assert_allclose(stack(getattr(res, name)), ref[name], rtol=0, atol=1e-9, err_msg=name)


def delayed_plant() -> Cantilever:
    """Input delays of D(s): 2.25 samples on a 6-pole y path (two modes and a pair of real poles, a zero pair),
    0.5 sample on z (first order) with a hysteresis delay on top, 3 whole samples on a coupling path."""
    base = awkward_plant()
    w1, w2 = 2 * np.pi * 300.0, 2 * np.pi * 1200.0
    d6 = Dynamics(zeros=[-4000 + 6000j, -4000 - 6000j],
                  poles=[complex(-0.04 * w1, w1), complex(-0.04 * w1, -w1), complex(-0.02 * w2, w2),
                         complex(-0.02 * w2, -w2), -150.0, -5000.0], delay_s=2.25 * TS)
    paths = dict(base.paths)
    paths[("y", "y")] = PlantPath(base.direct("y").hysteresis, d6)
    paths[("z", "z")] = PlantPath(base.direct("z").hysteresis, Dynamics([], [-900.0], delay_s=0.5 * TS))
    paths[("y", "z")] = PlantPath(base.paths[("y", "z")].hysteresis, Dynamics([], [-300.0], delay_s=3 * TS))
    # no quantisation: the rest output of y sits on a half quantum, where 1e-16 decides the rounding
    return Cantilever(paths=paths, sample_time_s=TS, noise_std_um=base.noise_std_um, quantum_um=0.0,
                      voltage_limits_v=base.voltage_limits_v)


def test_delays_of_d_match_a_loop_simulated_forty_times_finer():
    """The kernel's plant side (whole samples as a ring buffer, the fraction as a state) against the plant of
    each path simulated at T/40 with its delay as whole fine steps; the internal model carries the delay too."""
    plant = delayed_plant()
    ctrl = hand_controller(plant, tau_s=0.01)
    for ax in ("y", "z"):                     # Ĝ with the delay: b starts with the whole samples
        m = int(plant.direct(ax).dynamics.delay_s / TS)
        assert np.all(ctrl.axes[ax].internal_model.b[: m + 1] == 0.0)
    rng = np.random.default_rng(4)
    r, d, noise = signals(400, rng)
    res = simulate_closed_loop(ctrl, plant, r, disturbance=d, noise_um=noise)
    ref = reference_loop_fine(plant, ctrl, r, d, noise, plant.quantum_um)
    for name in ("m", "y_true", "u", "v", "e"):
        np.testing.assert_allclose(stack(getattr(res, name)), ref[name], rtol=0, atol=1e-9, err_msg=name)
    # and the open-loop plant simulator (plant.py, through sensor_tf) agrees with the kernel's plant
    y = plant.noiseless_output(res.u, rest_voltage(ctrl))   # before k = 0 the loop was at rest
    for ax in ("y", "z"):
        np.testing.assert_allclose(y[ax] + res.d[ax], res.y_true[ax], rtol=0, atol=1e-9)


def test_kernel_matches_controller_replay_and_plant_simulator():
    plant = awkward_plant()
    ctrl = hand_controller(plant)
    rng = np.random.default_rng(2)
    r, d, noise = signals(2000, rng)
    res = simulate_closed_loop(ctrl, plant, r, disturbance=d, noise_um=noise)
    rep = ctrl.replay(res.r, res.m)
    for name in ("v", "u", "yhat", "e"):
        for ax in ("y", "z"):
            np.testing.assert_allclose(getattr(res, name)[ax], rep[name][ax], rtol=0, atol=1e-9,
                                       err_msg=f"{name} {ax}")
    # the plant part: the open-loop simulator driven by the kernel's voltages gives the same deflection
    y = plant.noiseless_output(res.u, rest_voltage(ctrl))   # before k = 0 the loop was at rest
    for ax in ("y", "z"):
        np.testing.assert_allclose(y[ax] + res.d[ax], res.y_true[ax], rtol=0, atol=1e-9)
    # the sensor: m = quantise(y_true + noise)
    for i, ax in enumerate(("y", "z")):
        np.testing.assert_allclose(res.m[ax], np.round((res.y_true[ax] + noise[:, i]) / 0.01) * 0.01, atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(tau=st.floats(0.001, 0.02), seed=st.integers(0, 2 ** 16), b0=st.floats(-0.5, 0.5))
def test_kernel_matches_reference_for_random_controllers(tau, seed, b0):
    plant = awkward_plant()
    rng = np.random.default_rng(seed)
    alpha = float(np.exp(-TS / tau))
    # an arbitrary stable Q with a direct term and three taps; and an arbitrary strictly causal Ĝ
    q = DiscreteTF([b0, 1 - alpha, -0.1 * b0], [1.0, -alpha])
    g = DiscreteTF([0.0, 0.02, 0.01, -0.005], [1.0, -1.6, 0.63])
    base = hand_controller(plant)
    ctrl = Controller(TS, {ax: AxisController(base.axes[ax].compensator, (-10, 10), q, g) for ax in ("y", "z")})
    r, d, noise = signals(300, rng)
    res = simulate_closed_loop(ctrl, plant, r, disturbance=d, noise_um=noise)
    ref = reference_loop(plant, ctrl, r, d, noise, plant.quantum_um)
    for name in ("m", "u", "v", "e"):
        np.testing.assert_allclose(stack(getattr(res, name)), ref[name], rtol=0, atol=1e-9, err_msg=name)


def test_noise_from_rng_and_ideal_sensor():
    plant = paper_cantilever()
    ctrl = hand_controller(plant)
    r = {"y": np.full(500, 10.0), "z": 0.0}
    ideal = simulate_closed_loop(ctrl, plant, r)
    assert np.array_equal(ideal.m["y"], ideal.y_true["y"])  # no noise, no quantisation
    a = simulate_closed_loop(ctrl, plant, r, rng=np.random.default_rng(5))
    b = simulate_closed_loop(ctrl, plant, r, rng=np.random.default_rng(5))
    assert np.array_equal(a.m["y"], b.m["y"])
    resid = a.m["z"] - a.y_true["z"]
    assert 0.01 < np.std(resid) < 0.03  # 20 nm noise, 10 nm quantum
    assert np.allclose(np.round(a.m["y"] / 0.01) * 0.01, a.m["y"], atol=1e-12)


def test_ten_seconds_of_both_axes_track_a_square_wave():
    """Speed is benchmarks/bench_loop.py's (a ratio against C); here 50 000 samples of both axes just work."""
    plant = paper_cantilever()
    ctrl = hand_controller(plant)
    n = int(10.0 / TS)
    r = {"y": np.where(np.arange(n) % 5000 < 2500, 20.0, 5.0), "z": np.where(np.arange(n) % 4000 < 2000, 3.0, 15.0)}
    res = simulate_closed_loop(ctrl, plant, r, rng=np.random.default_rng(0))
    assert res.n_samples == 50_000
    for ax in ("y", "z"):
        # the end of every half period is settled on its level (a few sensor quanta)
        ends = np.flatnonzero(np.diff(r[ax]) != 0)
        assert np.all(np.abs(res.y_true[ax][ends] - r[ax][ends]) < 0.1), ax


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler for the benchmark's C loop")
def test_benchmark_c_loop_computes_the_same():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_loop

    rows = bench_loop.run(sizes=(3000,), repeat=1)
    assert rows[0]["max_abs_diff"] < 1e-9


def test_bad_inputs():
    plant = paper_cantilever()
    ctrl = hand_controller(plant)
    with pytest.raises(ModelError, match="sample time|runs at"):
        simulate_closed_loop(ctrl, paper_cantilever(sample_time_s=1e-4), {"y": np.zeros(10), "z": 0.0})
    with pytest.raises(InputError, match="NaN"):
        simulate_closed_loop(ctrl, plant, {"y": np.array([0.0, np.nan]), "z": 0.0})
    with pytest.raises(InputError, match="shape"):
        simulate_closed_loop(ctrl, plant, np.zeros((10, 3)))
    with pytest.raises(InputError, match="unknown axes"):
        simulate_closed_loop(ctrl, plant, {"x": np.zeros(10)})
    with pytest.raises(InputError, match="disturbance"):
        simulate_closed_loop(ctrl, plant, {"y": np.zeros(10), "z": 0.0}, disturbance=np.zeros((9, 2)))
    one_axis = Controller(TS, {"y": ctrl.axes["y"]})
    with pytest.raises(ModelError, match="no axis z"):
        simulate_closed_loop(one_axis, plant, {"y": np.zeros(10), "z": 0.0})


def test_static_coupling_path_is_seen_one_sample_late():
    """A path with D(s) = 1 (no poles): the sensor reads the hysteresis output of the previous voltage."""
    base = paper_cantilever()
    paths = dict(base.paths)
    paths[("y", "z")] = PlantPath(base.paths[("y", "z")].hysteresis, Dynamics(zeros=[], poles=[]))
    plant = Cantilever(paths=paths)
    ctrl = hand_controller(plant)
    res = simulate_closed_loop(ctrl, plant, {"y": np.full(400, 10.0), "z": 0.0})
    direct_only = Cantilever(paths={k: v for k, v in paths.items() if k != ("y", "z")})
    h = paths[("y", "z")].hysteresis.output(np.clip(res.u["y"], -10, 10))
    expected = direct_only.noiseless_output(res.u)["z"] + np.concatenate([[0.0], h[:-1]])
    np.testing.assert_allclose(res.y_true["z"], expected, rtol=0, atol=1e-9)
    assert np.max(np.abs(h)) > 0.1
