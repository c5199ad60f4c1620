"""Hysteresis fits on recordings as real devices give them.

A device whose output falls as the voltage rises (fitted, inverted and controlled like a rising one),
and a recording that starts off the loop or with a start-up transient.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main as cli
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.identify.hysteresis import PIFit
from piezo_ident.identify.hysteresis.delay import warn_delay_range

TS = 1e-3
T = np.arange(8000) * TS
U = 5.0 + 5.0 * np.sin(2 * np.pi * 1.0 * T)          # starts mid-range, 0..10 V
TRUTH = PIModel(radii=[0.0, 1.0, 2.0, 3.0], weights=[2.0, 0.5, 0.3, 0.2], offset=-100.0)


def _fit(y, **kw) -> PIFit:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return PIFit(n_operators=kw.pop("n", 6), voltage_limits_v=(0.0, 10.0), **kw).fit(U, y, TS)


def test_pi_model_inverse_of_a_falling_characteristic():
    h = PIModel(radii=[0.0, 0.5, 1.2], weights=[-2.0, -0.6, 0.3], offset=-100.0, initial_state=[0.3, 0.1, -0.2])
    assert h.is_decreasing() and h.is_invertible()
    inv = h.inverse()
    assert np.all(inv.radii >= 0)
    u = 3.0 + 2.5 * np.sin(np.linspace(0, 30, 3000)) * np.linspace(0.3, 1.0, 3000)
    np.testing.assert_allclose(inv.output(h.output(u)), u, atol=1e-12)
    v = np.linspace(-96.0, -110.0, 200)
    np.testing.assert_allclose(h.output(inv.output(v), apply_delay=False), v, atol=1e-12)
    # negating the model negates the inverse's input: H^-1[v] = G^-1[-v]
    np.testing.assert_allclose(inv.output(v), h.negated().inverse().output(-v), atol=1e-12)


def test_mixed_sign_partial_sums_are_still_not_invertible():
    h = PIModel(radii=[0.0, 1.0], weights=[-1.0, 1.5])
    assert "not negative like the first weight" in h.invertibility_problem()
    with pytest.raises(ModelError, match="cannot be inverted"):
        h.inverse()


def test_falling_characteristic_is_fitted_like_the_rising_one():
    # the output falls as the voltage rises (sensor mounted the other way): it used to be refused
    y = TRUTH.output(U)
    with pytest.warns(PiezoIdentWarning, match="falls as the input rises"):
        neg = PIFit(n_operators=6, voltage_limits_v=(0.0, 10.0)).fit(U, -y, TS)
    pos = _fit(y)
    np.testing.assert_allclose(neg.model_.weights, -pos.model_.weights, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(neg.model_.radii, pos.model_.radii, rtol=1e-12)
    assert neg.model_.offset == pytest.approx(-pos.model_.offset, rel=1e-12)
    assert neg.metrics_.max_error_pct == pytest.approx(pos.metrics_.max_error_pct, rel=1e-6)
    assert neg.model_.is_invertible()
    # the compensator linearises the falling device: H(H^-1(v)) = v on a reference inside its range
    ref = -y[2000:4000]
    np.testing.assert_allclose(neg.model_.output(neg.model_.inverse().output(ref), apply_delay=False), ref,
                               atol=1e-9)


def test_cli_falling_device_end_to_end(tmp_path):
    """fit-dynamics, fit-hysteresis, synth-imc and validate on a device whose output falls with U."""
    from scipy.signal import cont2discrete, lfilter

    ts = 2e-4
    b, a = cont2discrete(([500.0], [1.0, 500.0]), ts, method="zoh")[:2]
    b = np.ravel(b)
    rng = np.random.default_rng(3)
    for ax in ("y", "z"):
        k = np.arange(4000)
        u = np.where(k < 1000, 0.0, 5.0)
        lin = -3.0 * u
        y = lfilter(b, a, lin) + rng.normal(0, 0.005, k.size)
        pd.DataFrame({"t": k * ts, f"u_{ax}": u, ax: y}).to_csv(tmp_path / f"step_{ax}.csv", index=False)
        t = np.arange(50_000) * ts
        us = 5.0 * np.sin(2 * np.pi * 1.0 * t)
        h = PIModel(radii=[0.0, 1.0, 2.5], weights=[-2.0, -0.6, -0.4], offset=0.0)
        ys = lfilter(b, a, h.output(us)) + rng.normal(0, 0.005, t.size)
        pd.DataFrame({"t": t, f"u_{ax}": us, ax: ys}).to_csv(tmp_path / f"sine_{ax}.csv", index=False)
    model = str(tmp_path / "model.json")
    run = CliRunner().invoke
    for ax in ("y", "z"):
        res = run(cli, ["fit-dynamics", str(tmp_path / f"step_{ax}.csv"), "--axis", ax, "-o", model,
                        "--zeros", "0", "--poles", "1"])
        assert res.exit_code == 0, res.output
        res = run(cli, ["fit-hysteresis", str(tmp_path / f"sine_{ax}.csv"), "--axis", ax, "-o", model,
                        "--operators", "3", "--voltage-limits", "-5", "5"])
        assert res.exit_code == 0, res.output
        assert "falls as the input rises" in res.output
    hyst = json.loads((tmp_path / "model.json").read_text())["axes"]["y"]["hysteresis"]
    assert hyst["weights"][0] < 0 and hyst["metrics"]["rms_error_um"] < 0.01
    ctrl = str(tmp_path / "controller.json")
    res = run(cli, ["synth-imc", model, "--settling-time", "0.02", "-o", ctrl])
    assert res.exit_code == 0, res.output
    comp = json.loads((tmp_path / "controller.json").read_text())["axes"]["y"]["compensator"]
    assert comp["weights"][0] < 0 and min(comp["radii"]) >= 0
    res = run(cli, ["validate", ctrl, "--model", model, "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["passed"] and summary["axes"]["y"]["step_um"] < 0


@pytest.mark.parametrize("delay", [0, 3])
def test_delay_is_not_taken_for_a_start_off_the_loop(delay):
    # All operator states at 0 while u starts at 5 V: the first sample jumps onto the loop.  The delay
    # used to be scanned with the initial state guessed as "u has always been u[0]", and came out
    # 19 samples (truth 0) with a 3.4 % max error on this exact, noise-free recording.
    y = TRUTH.output(np.concatenate([np.full(delay, U[0]), U[: U.size - delay]]))
    f = _fit(y)
    assert f.model_.delay_samples == delay
    assert f.metrics_.max_error_pct < 1e-3


def test_start_up_transient_is_left_out_with_a_warning_naming_its_time_range():
    # the real Model_Vi_Do.dat starts with the sensor settling (6.2 µm error against 0.9 µm after):
    # it used to be the reported max error and to bias the fit, with at most a hint that --start exists
    y = TRUTH.output(U) - 20.0 * np.exp(-np.arange(U.size) / 3.0)
    with pytest.warns(PiezoIdentWarning, match=r"transients .* 0-(\S+) s \(at the start\)") as rec:
        f = PIFit(n_operators=6, voltage_limits_v=(0.0, 10.0)).fit(U, y, TS)
    msg = next(str(w.message) for w in rec if "(at the start)" in str(w.message))
    end_s = float(msg.split("0-")[1].split()[0])
    # the transient is 20 µm with a 3 ms time constant: at least 40 ms, at most the first 5 % of the record
    assert 0.04 <= end_s <= 0.05 * U.size * TS
    assert f.result_.excluded_s == [[0.0, pytest.approx(end_s, rel=1e-3)]]
    # left out of the fit and of its errors: the model is the truth, to rounding
    assert f.metrics_.max_error_pct < 1e-3 and f.metrics_.n_samples == U.size - round(end_s / TS)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", PiezoIdentWarning)
        f = PIFit(n_operators=6, voltage_limits_v=(0.0, 10.0), start_s=0.3).fit(U, y, TS)
    assert not [w for w in seen if "transients" in str(w.message)] and f.result_.excluded_s == []
    assert f.metrics_.max_error_pct < 1e-3
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", PiezoIdentWarning)
        PIFit(n_operators=6, voltage_limits_v=(0.0, 10.0)).fit(U, TRUTH.output(U), TS)
    assert not [w for w in seen if "transients" in str(w.message)]


def test_poorly_determined_delay_is_warned_only_when_it_matters():
    u = 5.0 + 5.0 * np.sin(2 * np.pi * 1.0 * np.arange(8000) * 0.005)   # 1 Hz at 200 Hz, as the real run
    with pytest.warns(PiezoIdentWarning, match=r"delay is poorly determined: every delay from 2 to 6 samples "
                                               r"\(10-30 ms\).*up to 13 % of the amplitude at 1 Hz"):
        warn_delay_range(u, 0.005, 4, (2, 6))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # 1 ms at 0.1 Hz (the embedded dataset): 0.3 % of the amplitude
        warn_delay_range(5.0 * np.sin(2 * np.pi * 0.1 * np.arange(50_000) * 2e-4), 2e-4, 0, (0, 5))
        warn_delay_range(u, 0.005, 4, (3, 4))