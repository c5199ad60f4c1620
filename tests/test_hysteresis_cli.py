"""`piezo-ident fit-hysteresis` through click's CliRunner: exit codes, merge, JSON, plots, errors."""

from __future__ import annotations

import gzip
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import paper_cantilever

TS = 2e-4


def _write_csv(path: Path, u_y: np.ndarray, y: np.ndarray, z: np.ndarray | None = None) -> Path:
    t = np.arange(u_y.size) * TS
    z = np.zeros_like(y) if z is None else z
    rows = np.column_stack([t, u_y, np.zeros_like(u_y), y, z])
    header = "t,u_y,u_z,y,z\n"
    text = header + "\n".join(",".join(f"{v:.6f}" for v in r) for r in rows) + "\n"
    if path.suffix == ".gz":
        path.write_bytes(gzip.compress(text.encode()))
    else:
        path.write_text(text)
    return path


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Small simulated sine recordings (1 Hz, 2 s, 5 kHz) of the paper cantilever: 10 V and 5 V."""
    d = tmp_path_factory.mktemp("rec")
    plant = paper_cantilever(TS)
    rng = np.random.default_rng(5)
    t = np.arange(10_000) * TS
    out = {}
    for amp in (10.0, 5.0):
        u = amp * np.sin(2 * np.pi * t)
        m = plant.simulate({"y": u}, rng)
        out[amp] = _write_csv(d / f"sine_{amp:g}V.csv", u, m["y"], m["z"])
    return out


@pytest.fixture
def truth_without_hysteresis(tmp_path):
    """A model file holding the true dynamics (and other sections) but no hysteresis."""
    doc = paper_cantilever(TS).to_model()
    for ax in doc["axes"].values():
        ax.pop("hysteresis")
        for c in ax.get("coupling", {}).values():
            c.pop("hysteresis")
    doc["axes"]["y"]["note"] = {"kept": True}
    path = tmp_path / "model.json"
    path.write_text(json.dumps(doc))
    return path


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_help_text():
    res = run("fit-hysteresis", "--help")
    assert res.exit_code == 0
    for opt in ("--axis", "--operators", "--validate", "--delay", "--start", "--monotone", "--with-dynamics",
                "--from-axis", "--plot", "--json", "--input-col", "--sample-time"):
        assert opt in res.output


def test_fit_new_file_with_validation_and_json(recordings, tmp_path):
    out = tmp_path / "m.json"
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", out, "--validate", recordings[5.0],
              "--operators", "8", "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["n_operators"] == 8 and summary["dynamics_accounted"] is False
    assert summary["validation"]["rms_error_pct"] < 1.0
    doc = json.loads(out.read_text())
    sec = doc["axes"]["y"]["hysteresis"]
    for key in ("radii", "weights", "offset", "initial_state", "delay_samples", "units", "metrics", "validation",
                "inverse", "sample_time", "source", "fit"):
        assert key in sec
    assert sec["source"] == "sine_10V.csv" and sec["sample_time"] == pytest.approx(TS)
    assert sec["validation"]["source"] == "sine_5V.csv"
    model = PIModel.from_dict(sec)
    inv = PIModel.from_dict(sec["inverse"])
    np.testing.assert_allclose(inv.weights, model.inverse().weights, rtol=1e-12)


def test_existing_dynamics_are_accounted_and_other_sections_kept(recordings, truth_without_hysteresis):
    path = truth_without_hysteresis
    before = json.loads(path.read_text())
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", path, "--validate", recordings[5.0])
    assert res.exit_code == 0, res.output
    assert "dynamics accounted for" in res.output and "wrote axes.y.hysteresis" in res.output
    doc = json.loads(path.read_text())
    y = doc["axes"]["y"]
    assert y["hysteresis"]["fit"]["dynamics_accounted"] is True
    assert y["hysteresis"]["metrics"]["dynamics_accounted"] is True
    # held-out 5 V error at the sensor-noise level once D(s) is accounted for
    assert y["hysteresis"]["validation"]["rms_error_um"] < 2 * 0.02
    assert y["dynamics"] == before["axes"]["y"]["dynamics"]
    assert y["note"] == {"kept": True} and doc["axes"]["z"] == before["axes"]["z"]
    assert y["coupling"] == before["axes"]["y"]["coupling"]


def test_coupling_path_stored_under_coupling(recordings, truth_without_hysteresis):
    path = truth_without_hysteresis
    res = run("fit-hysteresis", recordings[10.0], "--axis", "z", "--from-axis", "y", "-o", path,
              "--operators", "3", "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["path"] == "y->z" and summary["dynamics_accounted"] is True
    doc = json.loads(path.read_text())
    sec = doc["axes"]["z"]["coupling"]["y"]["hysteresis"]
    assert "inverse" not in sec and sec["fit"]["settings"]["invertible"] is False
    assert "hysteresis" not in doc["axes"]["z"]
    truth = paper_cantilever(TS).paths[("y", "z")].hysteresis
    u = 10 * np.sin(2 * np.pi * np.arange(10_000) * TS)
    err = PIModel.from_dict(sec).output(u) - truth.output(u)
    assert np.max(np.abs(err)) < 0.05 * np.ptp(truth.output(u))     # 0.6 µm path, 20 nm noise


def test_auto_operators_prints_the_table(recordings, tmp_path):
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", tmp_path / "m.json", "--operators", "auto")
    assert res.exit_code == 0, res.output
    assert "held-out RMS %" in res.output and "<- chosen" in res.output


def test_plots_are_written(recordings, tmp_path):
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", tmp_path / "m.json", "--operators", "7",
              "--plot", tmp_path / "figs")
    assert res.exit_code == 0, res.output
    for name in ("hysteresis_y_loops.png", "hysteresis_y_compensated.png"):
        png = tmp_path / "figs" / name
        assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


# --------------------------------------------------------------------------- errors: exit 2, nothing written

def _assert_clean_failure(res, path: Path, before: bytes | None, fragment: str):
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    assert res.stderr.startswith("Error: ") and fragment in res.stderr
    if before is None:
        assert not path.exists()
    else:
        assert path.read_bytes() == before
    assert not list(path.parent.glob(f".{path.name}.*.tmp"))


def test_missing_recording(tmp_path):
    out = tmp_path / "m.json"
    res = run("fit-hysteresis", tmp_path / "nope.csv", "--axis", "y", "-o", out)
    _assert_clean_failure(res, out, None, "nope.csv")


def test_not_persistently_exciting_input(tmp_path):
    u = np.linspace(-10, 10, 5000)
    data = _write_csv(tmp_path / "ramp.csv", u, paper_cantilever().direct("y").hysteresis.output(u))
    out = tmp_path / "m.json"
    out.write_text(json.dumps({"schema": "piezo-ident/model", "version": 1, "axes": {}}))
    before = out.read_bytes()
    res = run("fit-hysteresis", data, "--axis", "y", "-o", out)
    _assert_clean_failure(res, out, before, "never changes direction")


def test_with_dynamics_but_model_has_none(recordings, tmp_path):
    out = tmp_path / "m.json"
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", out, "--with-dynamics")
    _assert_clean_failure(res, out, None, "run fit-dynamics first")
    out.write_text(json.dumps({"schema": "piezo-ident/model", "version": 1, "axes": {"y": {}}}))
    before = out.read_bytes()
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", out, "--with-dynamics")
    _assert_clean_failure(res, out, before, "has none")


@pytest.mark.parametrize("args, fragment", [
    (["--operators", "abc"], "--operators must be"),
    (["--operators", "0"], "between 1 and 100"),
    (["--delay", "-3"], "--delay must be"),
    (["--start", "99"], "leaves fewer than 16 samples"),
    (["--input-col", "volts"], "volts"),
])
def test_bad_options(recordings, tmp_path, args, fragment):
    out = tmp_path / "m.json"
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", out, *args)
    _assert_clean_failure(res, out, None, fragment)


def test_not_a_model_file_is_left_untouched(recordings, tmp_path):
    out = tmp_path / "m.json"
    out.write_text('{"schema": "something-else"}')
    before = out.read_bytes()
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", out)
    _assert_clean_failure(res, out, before, "not a piezo-ident model file")


@pytest.mark.parametrize("edit,fragment", [
    (lambda ax: ax.__setitem__("voltage_limits", [-10.0]), "axes/y/voltage_limits: it has 1 entry"),
    (lambda ax: ax.__setitem__("voltage_limits", "ab"), "axes/y/voltage_limits: \"ab\" is not an array"),
    (lambda ax: ax.__setitem__("voltage_limits", [10.0, -10.0]), "voltage_limits must be [low, high]"),
    (lambda ax: ax.__setitem__("coupling", []), "axes/y/coupling: [] is not a JSON object"),
])
def test_malformed_model_sections_are_one_sentence(recordings, truth_without_hysteresis, edit, fragment):
    doc = json.loads(truth_without_hysteresis.read_text())
    edit(doc["axes"]["y"])
    truth_without_hysteresis.write_text(json.dumps(doc))
    before = truth_without_hysteresis.read_bytes()
    res = CliRunner().invoke(main, ["fit-hysteresis", str(recordings[10.0]), "--axis", "y",
                                    "-o", str(truth_without_hysteresis), "--operators", "3"])
    assert res.exit_code == 2, res.output
    assert fragment in res.output and "Traceback" not in res.output
    assert truth_without_hysteresis.read_bytes() == before


def test_axis_that_is_not_an_object_is_refused(tmp_path):
    from piezo_ident.errors import ModelError
    from piezo_ident.io.modelfile import check_model

    with pytest.raises(ModelError, match=r"at axes/y: \[1\] is not a JSON object"):
        check_model({"schema": "piezo-ident/model", "version": 1, "axes": {"y": [1]}})


def test_stated_voltage_limits_are_the_axis_limits_synth_imc_uses(recordings, tmp_path):
    # --voltage-limits was only the fit's stated range: a 0..100 V user got a controller clipping at ±10 V
    from piezo_ident.control.imc import synthesize_controller

    path = tmp_path / "model.json"
    res = run("fit-hysteresis", recordings[10.0], "--axis", "y", "-o", path, "--operators", "5",
              "--voltage-limits", "-12", "12")
    assert res.exit_code == 0, res.output
    assert json.loads(path.read_text())["axes"]["y"]["voltage_limits"] == [-12.0, 12.0]
    res = run("fit-hysteresis", recordings[10.0], "--axis", "z", "--from-axis", "y", "-o", path,
              "--operators", "3", "--voltage-limits", "-11", "11")
    assert res.exit_code == 0, res.output
    doc = json.loads(path.read_text())
    assert "voltage_limits" not in doc["axes"]["z"] and doc["axes"]["y"]["voltage_limits"] == [-12.0, 12.0]
    # a later fit without the option keeps them, and reads them as its stated range
    res = run("fit-hysteresis", recordings[5.0], "--axis", "y", "-o", path, "--operators", "5", "--json")
    assert res.exit_code == 0, res.output
    doc = json.loads(path.read_text())
    assert doc["axes"]["y"]["voltage_limits"] == [-12.0, 12.0]
    assert doc["axes"]["y"]["hysteresis"]["fit"]["settings"]["voltage_limits_v"] == [-12.0, 12.0]
    doc["axes"]["z"] = {k: v for k, v in doc["axes"]["y"].items() if k != "coupling"}   # synth needs both axes
    from piezo_ident.models.dynamics import paper_dynamics

    for ax in ("y", "z"):
        doc["axes"][ax]["dynamics"] = paper_dynamics()[ax].to_dict()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ctrl = synthesize_controller(doc, 0.02).controller
    assert tuple(ctrl.axes["y"].voltage_limits_v) == (-12.0, 12.0)


def test_three_pole_dynamics_from_the_model_file_are_accounted_for(tmp_path):
    """A 3-pole D(s) (as fit-dynamics reports one) used to stop fit-hysteresis: 'D(s) of order 4 is not supported'."""
    from scipy.signal import lfilter, lfilter_zi

    from piezo_ident.models.dynamics import Dynamics

    dyn = Dynamics(zeros=[-7461.0], poles=[-172.0, -2333.0, -9000.0])
    hyst = paper_cantilever(TS).direct("y").hysteresis
    b, a = dyn.sensor_tf(TS)
    assert len(a) == 4                                     # 3 poles and the sensor's sample of delay
    rng = np.random.default_rng(8)
    t = np.arange(10_000) * TS
    paths = {}
    for amp in (10.0, 5.0):
        u = amp * np.sin(2 * np.pi * t)
        h = hyst.output(u)
        y = lfilter(b, a, h, zi=lfilter_zi(b, a) * h[0])[0] + rng.normal(0.0, 0.02, u.size)
        paths[amp] = _write_csv(tmp_path / f"sine_{amp:g}V.csv", u, y)
    model = tmp_path / "model.json"
    model.write_text(json.dumps({"schema": "piezo-ident/model", "version": 1,
                                 "axes": {"y": {"dynamics": dyn.to_dict()}}}))
    res = run("fit-hysteresis", paths[10.0], "--axis", "y", "-o", model, "--validate", paths[5.0], "--json",
              "--with-dynamics")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["dynamics_accounted"] is True
    assert summary["validation"]["rms_error_um"] < 1.2 * 0.02       # the sensor noise


def test_output_in_nm_gives_the_x1000_model_without_a_solver_warning(tmp_path):
    """The same recording with the output in nm (no unit stated, read as um): no third-party warning."""
    plant = paper_cantilever(TS)
    t = np.arange(10_000) * TS
    u = 10.0 * np.sin(2 * np.pi * t)
    y = plant.simulate({"y": u}, np.random.default_rng(9))["y"]
    sections = {}
    for name, scale in (("um", 1.0), ("nm", 1000.0)):
        out = tmp_path / f"{name}.json"          # the true D(s) in the model file, as after fit-dynamics
        out.write_text(json.dumps({"schema": "piezo-ident/model", "version": 1,
                                   "axes": {"y": {"dynamics": plant.direct("y").dynamics.to_dict()}}}))
        args = ["fit-hysteresis", str(_write_csv(tmp_path / f"{name}.csv", u, scale * y)), "--axis", "y",
                "-o", str(out), "--operators", "7"]
        if name == "nm":   # 60 mm read as um: refused, naming the likely unit mistake (issues #11, #19) ...
            res = CliRunner().invoke(main, args)
            assert res.exit_code == 2 and "if it is in nm, give --output-unit nm" in res.stderr, res.output
            args.append("--trust-units")          # ... unless the user says the scale is right
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 0, res.output
        warned = [line for line in res.output.splitlines() if "warning" in line.lower()]
        assert "inaccurate" not in res.output.lower(), res.output
        assert not warned, res.output
        sections[name] = json.loads(out.read_text())["axes"]["y"]["hysteresis"]
    um, nm = sections["um"], sections["nm"]
    assert nm["fit"]["solver"]["status"] == "optimal"
    np.testing.assert_allclose(nm["radii"], um["radii"], rtol=0, atol=1e-6)                 # V
    np.testing.assert_allclose(np.array(nm["weights"]) / 1000.0, um["weights"], rtol=1e-6, atol=1e-9)
    assert nm["metrics"]["rms_error_um"] == pytest.approx(1000.0 * um["metrics"]["rms_error_um"], rel=1e-6)
