"""Units in recording headers through the CLI (issue #11): read or refused, never ignored.

Each case runs ``fit-dynamics`` / ``fit-hysteresis`` / ``validate`` through ``click.testing.CliRunner`` as in
``test_cli_audit.py``: a converted file must give the model of the file in V and µm; a refused one exits 2 with one
``Error:`` sentence on stderr that names the column and what to do, and leaves MODEL.json untouched.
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
DATA = REPO / "datasets" / "paper-cantilever"
STEP_Y = DATA / "step_y_10V.csv.gz"
# a unit mistake is a factor 1000 (mV for V, nm for µm); a correct conversion changes the data by rounding only
# (relative 1e-16), which moves the fitted gain by far less than its own uncertainty (about 1e-3 here)
SAME_FIT_RTOL = 1e-6


def run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def bad(args, model: Path, contains: list[str]) -> str:
    """Exit 2, one 'Error: ...' sentence holding every word of ``contains``, no traceback, ``model`` untouched."""
    before = model.read_bytes() if model.exists() else None
    res = run(list(args) + ["-o", model, "--json"])
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout
    errors = [line for line in res.stderr.splitlines() if line.startswith("Error: ")]
    assert len(errors) == 1 and errors[0].endswith("."), res.stderr
    # --json: the same sentence as one JSON object on stdout, and nothing else there
    assert json.loads(res.stdout) == {"error": errors[0][len("Error: "):]}, res.stdout
    for word in contains:
        assert word in errors[0], (word, errors[0])
    assert (model.read_bytes() if model.exists() else None) == before
    return errors[0]


def static_gain(args, model: Path) -> float:
    res = run(["fit-dynamics", *args, "--axis", "y", "-o", model, "--json"])
    assert res.exit_code == 0, res.stderr
    return float(json.loads(res.stdout)["static_gain"])


@pytest.fixture(scope="module")
def step():
    return pd.read_csv(STEP_Y)


@pytest.fixture(scope="module")
def reference_gain(step, tmp_path_factory):
    """K of the step recording as shipped (t in s, u_y in V, y in µm): about 2.96 µm/V."""
    return static_gain([STEP_Y], tmp_path_factory.mktemp("ref") / "model.json")


def write(path: Path, columns: dict) -> Path:
    """A CSV recording of ``{header: values}``, every double written exactly."""
    pd.DataFrame(columns).to_csv(path, index=False, float_format="%.17g")
    return path


@pytest.mark.parametrize("header, scale", [("u_y [mV]", 1e3), ("u_y (kV)", 1e-3), ("u_y [V]", 1.0)])
def test_input_voltage_unit_in_the_header_is_converted(step, reference_gain, tmp_path, header, scale):
    # 'u_y [mV]' gave a gain 1000 times too small, with exit 0
    data = write(tmp_path / "mv.csv", {"t": step["t"], header: step["u_y"] * scale, "y": step["y"]})
    assert static_gain([data], tmp_path / "m.json") == pytest.approx(reference_gain, rel=SAME_FIT_RTOL)


def test_input_column_named_by_option_with_a_unit(step, reference_gain, tmp_path):
    data = write(tmp_path / "kv.csv", {"t": step["t"], "u [kV]": step["u_y"] * 1e-3, "y": step["y"]})
    assert static_gain([data, "--input-col", "u"], tmp_path / "m.json") == pytest.approx(reference_gain,
                                                                                         rel=SAME_FIT_RTOL)


def test_input_with_a_length_unit_is_refused(step, tmp_path):
    data = write(tmp_path / "um.csv", {"t": step["t"], "u_y [um]": step["u_y"], "y": step["y"]})
    bad(["fit-dynamics", data, "--axis", "y"], tmp_path / "m.json",
        ["um.csv", "'u_y [um]'", "'um'", "not a voltage"])


def test_sensor_volts_without_a_gain_are_refused(step, tmp_path):
    # 'y [V]' was read as µm as it stood, exit 0
    data = write(tmp_path / "volts.csv", {"t": step["t"], "u_y": step["u_y"], "y [V]": step["y"] / 4.0})
    bad(["fit-dynamics", data, "--axis", "y"], tmp_path / "m.json",
        ["volts.csv", "'y [V]'", "sensor output in V", "--sensor-gain", "µm/V"])


@pytest.mark.parametrize("header", ["y [V]", "y [mV]", "y"])
def test_sensor_volts_with_the_gain_give_the_same_model(step, reference_gain, tmp_path, header):
    volts = step["y"] / 4.0 * (1e3 if header == "y [mV]" else 1.0)     # a 4 µm/V sensor
    data = write(tmp_path / "volts.csv", {"t": step["t"], "u_y": step["u_y"], header: volts})
    gain = static_gain([data, "--sensor-gain", 4], tmp_path / "m.json")
    assert gain == pytest.approx(reference_gain, rel=SAME_FIT_RTOL)


def test_sensor_gain_and_a_length_unit_contradict(step, tmp_path):
    data = write(tmp_path / "um.csv", {"t": step["t"], "u_y": step["u_y"], "y [um]": step["y"]})
    bad(["fit-dynamics", data, "--axis", "y", "--sensor-gain", "4"], tmp_path / "m.json",
        ["'y [um]'", "in um by its header", "--sensor-gain"])
    bad(["fit-dynamics", STEP_Y, "--axis", "y", "--sensor-gain", "4", "--output-unit", "nm"], tmp_path / "m.json",
        ["--output-unit", "--sensor-gain", "not both"])
    bad(["fit-dynamics", STEP_Y, "--axis", "y", "--sensor-gain", "0"], tmp_path / "m.json",
        ["nonzero number of µm per V", "--sensor-gain"])


@pytest.mark.parametrize("header", ["y [inch]", "y (furlong)", "y [A]"])
def test_unknown_output_unit_is_refused(step, tmp_path, header):
    # 'y [inch]' was read as µm, exit 0
    data = write(tmp_path / "inch.csv", {"t": step["t"], "u_y": step["u_y"], header: step["y"]})
    unit = header.split()[1][1:-1]
    bad(["fit-dynamics", data, "--axis", "y"], tmp_path / "m.json",
        ["inch.csv", f"'{header}'", f"'{unit}'", "neither a length", "--sensor-gain"])


def test_fit_hysteresis_takes_the_sensor_gain(tmp_path):
    t = np.arange(3000) * 2e-4
    u = 5.0 * np.sin(2 * np.pi * 2.0 * t)
    y_um = 3.0 * u + 0.4 * np.sin(2 * np.pi * 2.0 * t - 0.3)
    um = write(tmp_path / "um.csv", {"t": t, "u_y": u, "y": y_um})
    volts = write(tmp_path / "volts.csv", {"t": t, "u_y": u, "y [mV]": y_um / 0.025})   # 25 µm/V sensor
    weights = {}
    for name, data, extra in (("um", um, []), ("volts", volts, ["--sensor-gain", "25"])):
        model = tmp_path / f"{name}.json"
        res = run(["fit-hysteresis", data, "--axis", "y", "-o", model, "--operators", "3", "--delay", "0", *extra])
        assert res.exit_code == 0, res.stderr
        weights[name] = json.loads(model.read_text())["axes"]["y"]["hysteresis"]["weights"]
    np.testing.assert_allclose(weights["volts"], weights["um"], rtol=SAME_FIT_RTOL, atol=1e-9)
    bad(["fit-hysteresis", volts, "--axis", "y", "--operators", "3"], tmp_path / "m.json",
        ["'y [mV]'", "--sensor-gain"])


@pytest.mark.parametrize("name", ["rec.csv", "rec.csv.gz", "rec.dat"])
def test_a_binary_file_under_a_text_name_is_not_a_text_recording(step, tmp_path, name):
    parquet = tmp_path / "rec.parquet"
    step.to_parquet(parquet)
    data = tmp_path / name
    if name.endswith(".gz"):
        import gzip

        data.write_bytes(gzip.compress(parquet.read_bytes()))
    else:
        data.write_bytes(parquet.read_bytes())
    bad(["fit-dynamics", data, "--axis", "y"], tmp_path / "m.json", [name, "is not a text recording", ".parquet"])


def test_the_resampling_hint_names_the_option(tmp_path):
    controller = tmp_path / "c1ms.json"
    res = run(["synth-imc", DATA / "truth.json", "--settling-time", "0.02", "--sample-time", "0.001",
               "-o", controller])
    assert res.exit_code == 0, res.stderr
    res = run(["validate", controller, "--model", DATA / "truth.json"])
    assert res.exit_code == 2
    errors = [line for line in res.stderr.splitlines() if line.startswith("Error: ")]
    assert len(errors) == 1 and "--resample" in errors[0] and "--sample-time" in errors[0], res.stderr
