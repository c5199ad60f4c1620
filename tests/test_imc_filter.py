"""The IMC filter F(z): what runs is the step-invariant image of the F(s) = 1/(τs+1)^n that is reported (issue #11)."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest
from scipy.signal import cont2discrete, lfilter

from piezo_ident.control.controller import save_controller
from piezo_ident.control.imc import continuous_filter, design_imc, filter_tf, synthesize_controller
from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.simulate.plant import PlantPath, paper_cantilever

TS = 2e-4


def prototype_step(t: np.ndarray, tau_s: float, order: int) -> np.ndarray:
    """Step response of 1/(τs+1)^n: 1 - exp(-t/τ) sum_{j<n} (t/τ)^j / j!."""
    x = t / tau_s
    return 1.0 - np.exp(-x) * sum(x ** j / math.factorial(j) for j in range(order))


@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("tau_samples", [0.7, 3.0, 30.0, 300.0])
def test_the_step_response_of_f_is_the_prototype_one_sample_early(order, tau_samples):
    tau = tau_samples * TS
    f = filter_tf(tau, order, TS)
    k = np.arange(int(12 * order * tau_samples) + 50)
    # to rounding of the direct-form recursion, whose n-fold pole near z = 1 amplifies it about (τ/T)^(n-1)
    atol = 1e-12 * max(1.0, tau_samples) ** (order - 1)
    np.testing.assert_allclose(f.filter(np.ones(k.size)), prototype_step((k + 1) * TS, tau, order), rtol=0, atol=atol)
    assert f.dc_gain() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(f.a, np.real(np.poly(np.full(order, math.exp(-TS / tau)))), rtol=1e-14, atol=1e-14)
    assert f.b.size == order and f.b[0] > 0


@pytest.mark.parametrize("order", [1, 2, 3])
def test_f_is_the_zoh_image_of_the_continuous_f_advanced_by_one_sample(order):
    tau = 2.3e-3
    num, den = continuous_filter(tau, order)
    numd, dend, _ = cont2discrete((num, den), TS, method="zoh")
    f = filter_tf(tau, order, TS)
    x = np.random.default_rng(order).normal(size=300)
    zoh = lfilter(np.ravel(numd), dend, x)
    assert abs(zoh[0]) < 1e-15                           # the ZOH image of a strictly proper F(s) delays one sample
    np.testing.assert_allclose(f.filter(x)[:-1], zoh[1:], rtol=1e-9, atol=1e-12)


def test_the_nominal_loop_of_a_second_order_plant_is_the_sampled_prototype():
    # the fast pole leaves one sampled zero at -0.09, which Q inverts: Ĝ₊ = z^-1 and T = z^-1 F, so at t = kT
    # the nominal response is 1 - exp(-t/τ)(1 + t/τ) exactly (with the cascade of two first-order sections, the
    # filter used before, it led that by about half a sample)
    des = design_imc(Dynamics([], [-2000.0, -50000.0]), 0.02, TS)
    assert des.filter_order == 2 and des.allpass_zeros.size == 0 and des.removed_zeros.size == 0
    t = np.arange(des.nominal.response.size) * TS
    np.testing.assert_allclose(des.nominal.response, prototype_step(t, des.tau_s, 2), atol=1e-9)
    assert 0.02 - TS <= des.nominal.settling_time_s <= 0.02


def test_the_f_written_to_controller_json_is_the_one_that_runs(tmp_path):
    """continuous_time.F of an order-2 axis, sampled (ZOH) and advanced a sample, is design.filter."""
    plant = paper_cantilever(TS)
    paths = dict(plant.paths)
    paths[("z", "z")] = PlantPath(paths[("z", "z")].hysteresis, Dynamics([], [-3000.0, -400.0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        res = synthesize_controller(dataclasses.replace(plant, paths=paths).to_model(), 0.02)
    save_controller(res.controller, tmp_path / "c.json")
    ax = json.loads((tmp_path / "c.json").read_text())["axes"]["z"]
    assert ax["design"]["filter_order"] == 2
    f_c = ax["continuous_time"]["F"]
    numd, dend, _ = cont2discrete((f_c["num"], f_c["den"]), TS, method="zoh")
    numd = np.ravel(numd)
    assert abs(numd[0]) < 1e-15 * np.max(np.abs(numd))
    np.testing.assert_allclose(numd[1:], ax["design"]["filter"]["b"], rtol=1e-9)
    np.testing.assert_allclose(dend, ax["design"]["filter"]["a"], rtol=1e-12)
