"""`piezo-ident fit-dynamics`: exit codes, the model-file merge, no file on error, figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.io.modelfile import new_model, write_json_atomic

DATASET = Path(__file__).resolve().parents[1] / "datasets" / "paper-cantilever"
STEP_Y = str(DATASET / "step_y_10V.csv.gz")
STEP_Z = str(DATASET / "step_z_10V.csv.gz")


def run(*args):
    return CliRunner().invoke(main, ["fit-dynamics", *map(str, args)], catch_exceptions=False)


def write_csv(path: Path, u: np.ndarray, y: np.ndarray, ts: float = 2e-4) -> Path:
    t = np.arange(u.size) * ts
    np.savetxt(path, np.column_stack([t, u, np.zeros_like(u), y, np.zeros_like(u)]), delimiter=",",
               header="t,u_y,u_z,y,z", comments="", fmt="%.6f")
    return path


def test_fit_writes_the_dynamics_section_and_keeps_the_rest(tmp_path):
    model = tmp_path / "model.json"
    doc = new_model()
    doc["axes"] = {"y": {"hysteresis": {"radii": [0.0], "weights": [3.0], "offset": 0.0}},
                   "z": {"dynamics": {"zeros": [], "poles": [[-300.0, 0.0]], "keep": "me"}}}
    write_json_atomic(model, doc)
    res = run(STEP_Y, "--axis", "y", "-o", model)
    assert res.exit_code == 0, res.output
    assert "fit 99.7" in res.output and "(s - 3600" in res.output
    out = json.loads(model.read_text())
    assert out["axes"]["y"]["hysteresis"]["weights"] == [3.0]
    assert out["axes"]["z"]["dynamics"] == {"zeros": [], "poles": [[-300.0, 0.0]], "keep": "me"}
    dyn = out["axes"]["y"]["dynamics"]
    for key in ("gain", "zeros", "poles", "num", "den", "static_gain", "sample_time", "metrics", "uncertainty",
                "noise_std_um", "quantum_um", "steps", "source"):
        assert key in dyn, key
    assert dyn["num"][-1] / dyn["den"][-1] == pytest.approx(1.0, rel=1e-12)
    assert len(dyn["uncertainty"]["poles_std"]) == 2
    assert dyn["metrics"]["n_samples"] == 1000 and 0 < dyn["metrics"]["n_rows_fitted"] <= 1000
    assert dyn["steps"][0]["time_s"] == pytest.approx(0.02)


def test_json_summary_validation_coupling_and_plots(tmp_path):
    model = tmp_path / "m.json"
    res = run(STEP_Z, "--axis", "z", "-o", model, "--validate", STEP_Z, "--json", "--plot", tmp_path / "figs")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["fit_percent"] > 99 and summary["validation"]["fit_percent"] > 99
    assert summary["orders"] == {"zeros": 2, "poles": 2}
    for f in summary["figures"]:
        assert Path(f).stat().st_size > 10_000
    res = run(STEP_Z, STEP_Z, "--axis", "z", "-o", tmp_path / "two.json", "--json")   # files fitted together
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["n_steps"] == 2
    res = run(STEP_Y, "--axis", "z", "--from-axis", "y", "-o", model)
    assert res.exit_code == 0, res.output
    doc = json.loads(model.read_text())
    assert "dynamics" in doc["axes"]["z"]                                  # the direct fit is kept
    cross = doc["axes"]["z"]["coupling"]["y"]["dynamics"]
    assert cross["order_selection"]["criterion"] == "BIC"
    assert cross["static_gain"] == pytest.approx(0.06, rel=0.05)


def test_bad_input_exit_2_no_file_no_traceback(tmp_path):
    flat = write_csv(tmp_path / "flat.csv", np.where(np.arange(600) > 0, 0.0, 0.0), np.zeros(600))
    ramp = write_csv(tmp_path / "ramp.csv", np.linspace(0, 10, 600), np.linspace(0, 30, 600))
    model = tmp_path / "model.json"
    for args in ([flat, "--axis", "y", "-o", model],
                 [ramp, "--axis", "y", "-o", model],
                 [STEP_Y, "--axis", "y", "-o", model, "--zeros", "3", "--poles", "2"],
                 [tmp_path / "missing.csv", "--axis", "y", "-o", model]):
        res = run(*args)
        assert res.exit_code == 2, (args, res.output)
        assert res.stderr.startswith("Error: ") and "Traceback" not in res.output + res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
        assert not model.exists()
    # an existing model survives a failed run byte for byte; a foreign file is refused before fitting
    write_json_atomic(model, new_model())
    before = model.read_bytes()
    assert run(ramp, "--axis", "y", "-o", model).exit_code == 2
    assert model.read_bytes() == before
    foreign = tmp_path / "foreign.json"
    foreign.write_text('{"something": "else"}')
    res = run(STEP_Y, "--axis", "y", "-o", foreign)
    assert res.exit_code == 2 and "not a piezo-ident model" in res.stderr
    assert foreign.read_text() == '{"something": "else"}'


def test_unsettled_step_is_a_warning_on_stderr(tmp_path):
    from scipy.signal import lfilter

    from piezo_ident.models.dynamics import Dynamics

    u = np.zeros(200)
    u[100:] = 10.0
    b, a = Dynamics([], [-40.0, -900.0]).sensor_tf(2e-4)
    y = 3 * lfilter(b, a, u) + np.random.default_rng(0).normal(0, 0.02, u.size)
    path = write_csv(tmp_path / "short.csv", u, y)
    res = run(path, "--axis", "y", "-o", tmp_path / "m.json", "--zeros", "0")
    assert res.exit_code == 0, res.output
    assert "warning: the step does not settle" in res.stderr
    assert (tmp_path / "m.json").exists()


def test_real_sine_recording_has_no_step(tmp_path, REAL_DATA):  # noqa: N803
    # a measured 1 Hz sine (no step): one clear sentence, exit 2, no model written
    res = run(REAL_DATA / "Model_Vi_Do.dat", "--axis", "y", "-o", tmp_path / "m.json", "--input-col", "1",
              "--output-col", "5", "--time-col", "none", "--sample-time", "0.005")
    assert res.exit_code == 2
    assert "no step in the input column" in res.stderr
    assert not (tmp_path / "m.json").exists()
