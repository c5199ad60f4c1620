"""A new user's unit mistakes (issue #19), through the CLI: refused with exit 2 and one sentence that names the
likely mistake and the option or header that states the unit; ``--trust-units`` or the right unit lets through.

Each case is a factor of 1000 on a real recording of the paper's cantilever (0.2 ms, 0..10 V, about 30 µm):
V values under ``u_y [mV]`` (K read as 2998 µm/V, exit 0 before), µm values under ``y [nm]`` (3 nm/V, no word
before), s values under ``t [ms]`` (0.2 µs, an OSQP message before); a time column whose sample time is 1000
times the model's other sections'; a 10 kV amplifier whose limits the user stated (a warning before).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main

REPO = Path(__file__).resolve().parents[1]
STEP_Y = REPO / "datasets" / "paper-cantilever" / "step_y_10V.csv.gz"
TRUST = "give --trust-units if the recording's scale is right"


def run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def refused(args, model: Path, *fragments) -> str:
    """Exit 2, one sentence on stderr with every fragment, the JSON error on stdout, no model written."""
    before = model.read_bytes() if model.exists() else None
    res = run(list(args) + ["-o", model, "--json"])
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr
    lines = [line for line in res.stderr.splitlines() if not line.startswith("warning: ")]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and lines[0].endswith("."), res.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    assert json.loads(res.stdout) == {"error": lines[0][len("Error: "):]}
    assert (model.read_bytes() if model.exists() else None) == before
    return lines[0]


def accepted(args, model: Path) -> dict:
    res = run(list(args) + ["-o", model, "--json"])
    assert res.exit_code == 0, res.stderr
    assert "piezo actuator" not in res.stderr and "in mV" not in res.stderr, res.stderr
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def step():
    return pd.read_csv(STEP_Y)


def write(path: Path, columns: dict) -> Path:
    pd.DataFrame(columns).to_csv(path, index=False, float_format="%.17g")
    return path


def test_volts_under_a_millivolt_header(step, tmp_path):
    data = write(tmp_path / "mv.csv", {"t": step["t"], "u_y [mV]": step["u_y"], "y": step["y"]})
    refused(["fit-dynamics", data, "--axis", "y"], tmp_path / "m.json",
            "mv.csv", "static gain of 3003 µm/V (3 mm/V)", "the input column 'u_y' is in mV by its header",
            "if its values are in V, correct the header to 'u_y [V]'", TRUST)
    # the user who means it: K is then 1000 times the file's in V
    k = accepted(["fit-dynamics", data, "--axis", "y", "--trust-units"], tmp_path / "m.json")["static_gain"]
    assert 2900 < k < 3000


def test_micrometres_under_a_nanometre_header(step, tmp_path):
    data = write(tmp_path / "nm.csv", {"t": step["t"], "u_y": step["u_y"], "y [nm]": step["y"]})
    refused(["fit-dynamics", data, "--axis", "y"], tmp_path / "m.json",
            "nm.csv", "output column 'y' gives a static gain of", "nm/V) (in nm by its header)",
            "less than a piezo positioner gives", "correct its header to 'y [um]'", TRUST)
    fixed = write(tmp_path / "um.csv", {"t": step["t"], "u_y": step["u_y"], "y [um]": step["y"]})
    assert 2.9 < accepted(["fit-dynamics", fixed, "--axis", "y"], tmp_path / "m2.json")["static_gain"] < 3.0


def test_seconds_under_a_millisecond_header(step, tmp_path):
    data = write(tmp_path / "ms.csv", {"t [ms]": step["t"], "u_y": step["u_y"], "y": step["y"]})
    refused(["fit-dynamics", data, "--axis", "y"], tmp_path / "m.json",
            "ms.csv", "time column 't [ms]' (in ms by its header) gives a sample time of 2e-07 s (0.2 µs)",
            "if it is in s, write 't' or 't [s]' as its header", TRUST)
    refused(["fit-hysteresis", data, "--axis", "y", "--operators", "3"], tmp_path / "m.json", "0.2 µs", TRUST)
    ms = write(tmp_path / "ms_right.csv", {"t [ms]": step["t"] * 1e3, "u_y": step["u_y"], "y": step["y"]})
    assert 2.9 < accepted(["fit-dynamics", ms, "--axis", "y"], tmp_path / "m2.json")["static_gain"] < 3.0


def _sine(path: Path, t_scale: float = 1.0, u_scale: float = 1.0, y_scale: float = 1.0, ts: float = 2e-4):
    """A 2 Hz sine of ±5 V into a 3 µm/V stage with a loop (time, input, output scaled as given)."""
    t = np.arange(5000) * ts
    u = 5.0 * np.sin(2 * np.pi * 2.0 * t)
    y = 3.0 * u + 0.4 * 5.0 * np.sin(2 * np.pi * 2.0 * t - 0.5)
    return write(path, {"t": t * t_scale, "u_y": u * u_scale, "y": y * y_scale})


def test_a_time_column_far_from_the_models_other_sections(step, tmp_path):
    model = tmp_path / "m.json"
    accepted(["fit-dynamics", STEP_Y, "--axis", "y", "--zeros", "0", "--poles", "2"], model)
    # the sine's time column holds ms but its header says nothing: 0.2 s, plausible on its own, 1000x the steps'
    data = _sine(tmp_path / "sine_ms.csv", t_scale=1e3)
    refused(["fit-hysteresis", data, "--axis", "y", "--operators", "3"], model,
            "sine_ms.csv", "time column 't' (read as s: no unit in its header) gives a sample time of 0.2 s",
            "axes.y.dynamics of the model file was fitted at 0.0002 s", "1e+03 times shorter", "'t [ms]'", TRUST)
    # the same in the other direction, into the other axis: a dynamics fit whose time is 1000x too fine
    fine = write(tmp_path / "steps_fine.csv", {"t [ms]": step["t"] * 1e3, "u_z": step["u_y"], "z": step["y"]})
    accepted(["fit-dynamics", fine, "--axis", "z", "--zeros", "0", "--poles", "2"], model)
    # a second rate of the same rig (0.4 ms, twice the steps') is not a unit mistake
    accepted(["fit-hysteresis", _sine(tmp_path / "sine.csv", ts=4e-4), "--axis", "y", "--operators", "3"], model)


def test_a_kilovolt_amplifier_stated_by_the_user(tmp_path):
    # ±5 kV into a 0.1 µm/V stage (±0.5 mm): a long stack on a 10 kV amplifier is real
    data = _sine(tmp_path / "kv.csv", u_scale=1000.0, y_scale=1000.0 / 30.0)
    model = tmp_path / "m.json"
    refused(["fit-hysteresis", data, "--axis", "y", "--operators", "3"], model,
            "the input column 'u_y' spans 1e+04 V", "if it is in mV, write the unit in its header (e.g. 'u_y [mV]')",
            "state its range with --voltage-limits LO HI", TRUST)
    # stated limits that cover the input: no word about mV, no refusal, exit 0
    res = run(["fit-hysteresis", data, "--axis", "y", "--operators", "3", "--voltage-limits", "-5000", "5000",
               "-o", model])
    assert res.exit_code == 0, res.stderr
    assert "mV" not in res.stderr and "piezo" not in res.stderr, res.stderr
    assert json.loads(model.read_text())["axes"]["y"]["voltage_limits"] == [-5000.0, 5000.0]
    # limits stated too narrow for the input do not make the mV doubt go away
    refused(["fit-hysteresis", data, "--axis", "y", "--operators", "3", "--voltage-limits", "-10", "10"],
            tmp_path / "m2.json", "if it is in mV")
