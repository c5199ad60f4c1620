"""Scales no piezo actuator has (issue #11, #19): refused with one sentence that names the likely unit mistake.

More than 1 mm/V of static gain or an output range over 10 mm (a recording in nm read as µm, or V under a
header that says mV), an input over 2 kV that no stated limits cover (mV read as V), less than 10 nm/V on an
axis's own path (µm under a header that says nm, mm or m read as µm), a sample time outside 1 µs..1 s (s under
a header that says ms); refused (exit 2) by fit-hysteresis and fit-dynamics, let through by --trust-units or the
right unit, and never said for a plausible recording.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.identify.dynamics.from_files import fit_axis_dynamics
from piezo_ident.identify.hysteresis.from_files import fit_axis_hysteresis
from piezo_ident.io.units import implausible_sample_time, implausible_scale

TS = 1e-3


def test_the_sentence_names_the_likely_mistake_and_how_the_output_was_read():
    nm = implausible_scale("a.csv", "y", output_range_um=30_000.0, input_range_v=20.0, gain_um_per_v=1500.0)
    assert nm.startswith("Recording a.csv, output column 'y' spans 3e+04 µm (30 mm) (read as µm: no unit")
    assert "if it is in nm, give --output-unit nm" in nm
    gain = implausible_scale("a.csv", "y", output_range_um=3000.0, input_range_v=1.0, gain_um_per_v=3000.0)
    assert "static gain of 3000 µm/V (3 mm/V)" in gain and "more than a piezo actuator gives" in gain
    header = implausible_scale("a.csv", "y", output_range_um=30_000.0, header_unit="um")
    assert "(in um by its header)" in header and "check the unit in the header of column 'y'" in header
    sensor = implausible_scale("a.csv", "y", output_range_um=30_000.0, sensor_gain_um_per_v=2000.0)
    assert "sensor gain 2000 µm/V" in sensor and "check the sensor gain" in sensor
    volts = implausible_scale("a.csv", "y", output_range_um=30.0, input_col="u_y", input_range_v=10_000.0)
    assert "input column 'u_y' spans 1e+04 V" in volts and "if it is in mV" in volts
    assert "'u_y [mV]'" in volts and "--voltage-limits" in volts
    small = implausible_scale("a.csv", "y", output_range_um=3e-5, input_range_v=20.0, gain_um_per_v=1.5e-6)
    assert "less than a piezo positioner gives on its own axis" in small and "--output-unit mm" in small
    # the input's header says mV: V values under it are the likely mistake, named with the column's own name
    mv = implausible_scale("a.csv", "x3", output_range_um=60.0, input_col="u_x3", input_range_v=0.02,
                           gain_um_per_v=3000.0, input_header_unit="mV")
    assert "the input column 'u_x3' is in mV by its header" in mv and "'u_x3 [V]'" in mv
    # the output's header says nm: µm values under it
    nm_header = implausible_scale("a.csv", "a1", output_range_um=0.06, input_col="u_a1", input_range_v=20.0,
                                  gain_um_per_v=3e-3, header_unit="nm")
    assert "(3 nm/V) (in nm by its header)" in nm_header and "'a1 [um]'" in nm_header
    # plausible scales, and a tiny coupling path, say nothing
    assert implausible_scale("a.csv", "y", output_range_um=60.0, input_range_v=20.0, gain_um_per_v=3.0) is None
    assert implausible_scale("a.csv", "z", output_range_um=3e-5, input_range_v=20.0, gain_um_per_v=1.5e-6,
                             coupling=True) is None
    # at the bounds themselves: still plausible (1 mm/V, 10 mm, 2 kV, 10 nm/V)
    assert implausible_scale("a.csv", "y", output_range_um=10_000.0, input_range_v=2000.0,
                             gain_um_per_v=1000.0) is None
    assert implausible_scale("a.csv", "y", output_range_um=1.0, gain_um_per_v=1e-2) is None
    # a 10 kV amplifier whose limits were stated is no unit mistake
    assert implausible_scale("a.csv", "y", output_range_um=30.0, input_col="u_y", input_range_v=10_000.0,
                             limits_stated=True) is None


def test_the_sample_time_bounds():
    fast = implausible_sample_time("a.csv", "t [ms]", 2e-7)
    assert "time column 't [ms]' (in ms by its header) gives a sample time of 2e-07 s (0.2 µs)" in fast
    assert "if it is in s, write 't' or 't [s]' as its header" in fast
    slow = implausible_sample_time("a.csv", "time", 2.0)
    assert "(read as s: no unit in its header)" in slow and "'time [ms]'" in slow
    assert implausible_sample_time("a.csv", "t", 1e-6) is None and implausible_sample_time("a.csv", "t", 1.0) is None
    assert implausible_sample_time("a.csv", "t [us]", 2e-4) is None


def _sine_csv(path, scale: float, header: str = "y", amp_v: float = 5.0):
    t = np.arange(4000) * TS
    u = amp_v * np.sin(2 * np.pi * 1.0 * t)
    y = scale * (3.0 * u + 0.4 * np.sin(2 * np.pi * 1.0 * t - 0.5) * amp_v)
    pd.DataFrame({"t": t, "u_y": u, header: y}).to_csv(path, index=False)
    return path


def _step_csv(path, scale: float):
    from scipy.signal import cont2discrete, lfilter

    b, a = cont2discrete(([500.0], [1.0, 500.0]), TS, method="zoh")[:2]
    k = np.arange(3000)
    u = np.where(k < 500, 0.0, np.where(k < 1500, 2.0, 1.0))
    y = lfilter(np.ravel(b), a, 3.0 * u) + np.random.default_rng(1).normal(0, 0.002, k.size)
    pd.DataFrame({"t": k * TS, "u_y": u, "y": scale * y}).to_csv(path, index=False)
    return path


def _refused(fn, *fragments):
    with pytest.raises(InputError) as exc:
        fn()
    msg = str(exc.value)
    for f in fragments:
        assert f in msg, (f, msg)
    assert "give --trust-units if the recording's scale is right" in msg
    return msg


@pytest.mark.parametrize("amp_v, scale, fragment", [
    (5.0, 1000.0, "spans 3.357e+04 µm (33.6 mm)"),        # 34 mm: nm read as µm
    (0.1, 1000.0, "static gain of 3357 µm/V (3.36 mm/V)"),  # 0.67 mm range, but 3.4 mm/V
])
def test_fit_hysteresis_refuses_nm_read_as_um(tmp_path, amp_v, scale, fragment):
    data = _sine_csv(tmp_path / "sine.csv", scale, amp_v=amp_v)
    _refused(lambda: fit_axis_hysteresis(data, "y", operators=3, voltage_limits_v=(-amp_v, amp_v)),
             fragment, "if it is in nm, give --output-unit nm")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit_axis_hysteresis(data, "y", operators=3, voltage_limits_v=(-amp_v, amp_v), output_unit="nm")
        fit_axis_hysteresis(data, "y", operators=3, voltage_limits_v=(-amp_v, amp_v), trust_units=True)
    assert not [w for w in caught if issubclass(w.category, PiezoIdentWarning) and "piezo" in str(w.message)]


def test_cli_fit_hysteresis_header_that_says_um_over_nm_values(tmp_path):
    data = _sine_csv(tmp_path / "sine.csv", 1000.0, header="y [um]")
    model = tmp_path / "m.json"
    args = ["fit-hysteresis", str(data), "--axis", "y", "-o", str(model), "--operators", "3",
            "--voltage-limits", "-5", "5"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2 and not model.exists(), res.output
    assert res.stderr.startswith("Error: Recording sine.csv, output column 'y' spans 3.357e+04 µm (33.6 mm) (in um "
                                 "by its header), more than a piezo actuator moves"), res.stderr
    assert "check the unit in the header of column 'y'" in res.stderr and len(res.stderr.splitlines()) == 1
    assert CliRunner().invoke(main, args + ["--trust-units"]).exit_code == 0


def test_fit_dynamics_refuses_nm_read_as_um_and_takes_um(tmp_path):
    _refused(lambda: fit_axis_dynamics(_step_csv(tmp_path / "step_nm.csv", 1000.0), "y", n_zeros=0, n_poles=1),
             "step_nm.csv", "static gain of 30", "µm/V (3.0", "if it is in nm, give --output-unit nm")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit_axis_dynamics(_step_csv(tmp_path / "step_um.csv", 1.0), "y", n_zeros=0, n_poles=1)
    assert not [w for w in caught if issubclass(w.category, PiezoIdentWarning) and "piezo" in str(w.message)]


def test_cli_fit_dynamics_with_a_sensor_gain_that_is_off(tmp_path):
    step = _step_csv(tmp_path / "step.csv", 1.0)
    args = ["fit-dynamics", str(step), "--axis", "y", "-o", str(tmp_path / "m.json"), "--zeros", "0", "--poles", "1",
            "--sensor-gain", "1000"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2, res.output
    assert "converted with the sensor gain 1000 µm/V" in res.stderr and "check the sensor gain" in res.stderr
    assert CliRunner().invoke(main, args + ["--trust-units"]).exit_code == 0
