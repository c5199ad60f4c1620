"""Scales no piezo actuator has (issue #11): a warning that names the likely unit mistake.

More than 1 mm/V of static gain or an output range over 10 mm (a recording in nm read as µm), an
input over 2 kV (mV read as V), less than 1 nm/V on an axis's own path (mm or m read as µm); said by
fit-hysteresis and fit-dynamics (through their file layers) and never for a plausible recording.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.dynamics.from_files import fit_axis_dynamics
from piezo_ident.identify.hysteresis.from_files import fit_axis_hysteresis
from piezo_ident.io.units import implausible_scale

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
    small = implausible_scale("a.csv", "y", output_range_um=3e-5, input_range_v=20.0, gain_um_per_v=1.5e-6)
    assert "less than a piezo actuator gives on its own axis" in small and "--output-unit mm" in small
    # plausible scales, and a tiny coupling path, say nothing
    assert implausible_scale("a.csv", "y", output_range_um=60.0, input_range_v=20.0, gain_um_per_v=3.0) is None
    assert implausible_scale("a.csv", "z", output_range_um=3e-5, input_range_v=20.0, gain_um_per_v=1.5e-6,
                             coupling=True) is None
    # at the bounds themselves: still plausible (1 mm/V, 10 mm, 2 kV, 1 nm/V)
    assert implausible_scale("a.csv", "y", output_range_um=10_000.0, input_range_v=2000.0,
                             gain_um_per_v=1000.0) is None
    assert implausible_scale("a.csv", "y", output_range_um=1.0, gain_um_per_v=1e-3) is None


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


def _ours(caught) -> list[str]:
    return [str(w.message) for w in caught if issubclass(w.category, PiezoIdentWarning)
            and "piezo actuator" in str(w.message)]


@pytest.mark.parametrize("amp_v, scale, fragment", [
    (5.0, 1000.0, "spans 3.357e+04 µm (33.6 mm)"),        # 34 mm: nm read as µm
    (0.1, 1000.0, "static gain of 3357 µm/V (3.36 mm/V)"),  # 0.67 mm range, but 3.4 mm/V
])
def test_fit_hysteresis_says_nm_read_as_um(tmp_path, amp_v, scale, fragment):
    data = _sine_csv(tmp_path / "sine.csv", scale, amp_v=amp_v)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit_axis_hysteresis(data, "y", operators=3, voltage_limits_v=(-amp_v, amp_v))
    msgs = _ours(caught)
    assert len(msgs) == 1 and fragment in msgs[0] and "if it is in nm, give --output-unit nm" in msgs[0], msgs
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit_axis_hysteresis(data, "y", operators=3, voltage_limits_v=(-amp_v, amp_v), output_unit="nm")
    assert not _ours(caught)


def test_cli_fit_hysteresis_header_that_says_um_over_nm_values(tmp_path):
    data = _sine_csv(tmp_path / "sine.csv", 1000.0, header="y [um]")
    res = CliRunner().invoke(main, ["fit-hysteresis", str(data), "--axis", "y", "-o", str(tmp_path / "m.json"),
                                    "--operators", "3", "--voltage-limits", "-5", "5"])
    assert res.exit_code == 0, res.output
    assert ("warning: Recording sine.csv, output column 'y' spans 3.357e+04 µm (33.6 mm) (in um by its header), "
            "more than a piezo actuator moves") in res.output, res.output
    assert "check the unit in the header of column 'y'" in res.output


def test_fit_dynamics_says_nm_read_as_um_and_nothing_for_um(tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit_axis_dynamics(_step_csv(tmp_path / "step_nm.csv", 1000.0), "y", n_zeros=0, n_poles=1)
    msgs = _ours(caught)
    assert len(msgs) == 1 and "step_nm.csv" in msgs[0] and "static gain of 30" in msgs[0], msgs
    assert "µm/V (3.0" in msgs[0]
    assert "if it is in nm, give --output-unit nm" in msgs[0]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit_axis_dynamics(_step_csv(tmp_path / "step_um.csv", 1.0), "y", n_zeros=0, n_poles=1)
    assert not _ours(caught)


def test_cli_fit_dynamics_with_a_sensor_gain_that_is_off(tmp_path):
    step = _step_csv(tmp_path / "step.csv", 1.0)
    res = CliRunner().invoke(main, ["fit-dynamics", str(step), "--axis", "y", "-o", str(tmp_path / "m.json"),
                                    "--zeros", "0", "--poles", "1", "--sensor-gain", "1000"])
    assert res.exit_code == 0, res.output
    assert "converted with the sensor gain 1000 µm/V" in res.output and "check the sensor gain" in res.output
