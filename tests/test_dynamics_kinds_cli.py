"""fit-dynamics on every kind of data, through the CLI, to a controller validated on the true device.

The stage (tests/_stage.py): a 300 Hz mode (zeta 0.04), a 15 Hz real pole and an input delay of 2.6 samples
at 10 kHz, 10 nm sensor noise.  From one step (default options), a PRBS record and a frequency response
measured on the rig, fit-dynamics must find the mode within 1 % (the issue's acceptance asks it of the step)
and the delay within a tenth of a sample (the noise leaves it determined to ~0.02 samples); synth-imc then
designs on that model and validate runs the controller against the true plant (exit 0: every step settles
within 10 % of the spec).  Axis y's hysteresis is fitted by fit-hysteresis from a 2 Hz sine with the fitted
D(s) (its delay included: the hysteresis fit must then find no delay of its own); axis z is the truth's.

Bad input: one sentence on stderr, exit 2, no model file written.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main

sys.path.insert(0, str(Path(__file__).parent))
from _stage import DELAY_SAMPLES, MODE_HZ, MODE_ZETA, SLOW_HZ, TS, write_stage  # noqa: E402

DATASET = Path(__file__).resolve().parents[1] / "datasets" / "paper-cantilever"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def stage_files(tmp_path_factory):
    return write_stage(tmp_path_factory.mktemp("stage"))


def model_without_y(files, path: Path) -> Path:
    doc = json.loads(files["truth"].read_text())
    del doc["axes"]["y"]["dynamics"], doc["axes"]["y"]["hysteresis"]
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("kind, extra", [("step", ()), ("prbs", ()), ("frf", ("--sample-time", TS))])
def test_each_kind_of_data_to_a_controller_validated_on_the_true_device(stage_files, tmp_path, kind, extra):
    model = model_without_y(stage_files, tmp_path / "model.json")
    res = run("fit-dynamics", stage_files[kind], "--axis", "y", "-o", model, "--json", *extra)
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["kind"] == {"step": "step", "prbs": "broadband", "frf": "frf"}[kind]
    assert summary["orders"] == {"zeros": 0, "poles": 3}
    sec = json.loads(model.read_text())["axes"]["y"]["dynamics"]
    poles = np.array([complex(*p) for p in sec["poles"]])
    pair = poles[poles.imag > 0][0]
    assert abs(pair) / (2 * np.pi * MODE_HZ) == pytest.approx(1.0, abs=0.01)         # the mode within 1 %
    assert -pair.real / abs(pair) == pytest.approx(MODE_ZETA, rel=0.05)
    slow = poles[poles.imag == 0][0]
    assert -slow.real == pytest.approx(2 * np.pi * SLOW_HZ, rel=0.02)
    assert sec["delay_s"] / TS == pytest.approx(DELAY_SAMPLES, abs=0.1)
    assert sec["order_selection"]["candidates"] and sec["kind"] == summary["kind"]
    res = run("fit-hysteresis", stage_files["sine"], "--axis", "y", "-o", model, "--json")
    assert res.exit_code == 0, res.output
    hyst = json.loads(model.read_text())["axes"]["y"]["hysteresis"]
    assert hyst["delay_samples"] == 0                       # the delay is D's: not counted twice
    assert hyst["fit"]["dynamics_accounted"] is True
    assert hyst["metrics"]["rms_error_um"] < 1.5 * 0.01     # the sensor noise (10 nm) and little more
    ctrl = tmp_path / "controller.json"
    res = run("synth-imc", model, "--settling-time", 0.02, "-o", ctrl, "--json")
    assert res.exit_code == 0, res.output
    g = json.loads(ctrl.read_text())["axes"]["y"]["internal_model"]
    assert g["b"][:3] == [0.0, 0.0, 0.0] and len(g["a"]) == 4       # the delay's two whole samples, 3 poles
    res = run("validate", ctrl, "--model", stage_files["truth"], "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["passed"] is True


def test_verbose_lists_the_candidates_and_the_rule_is_in_the_help(tmp_path):
    """An analyser's (continuous-time) frequency response of the stage, read without a sample time."""
    from _stage import stage_dynamics

    f = np.geomspace(5.0, 4000.0, 200)
    d = stage_dynamics()
    s = 2j * np.pi * f
    h = 2.6 * d(s) * np.exp(-s * d.delay_s)
    h = h * (1 + 0.005 * np.random.default_rng(1).standard_normal(f.size))
    path = tmp_path / "analyser.csv"
    np.savetxt(path, np.column_stack([f, np.abs(h), np.degrees(np.angle(h))]), delimiter=",",
               header="f,mag,phase_deg", comments="", fmt="%.10g")
    res = run("fit-dynamics", path, "--axis", "y", "-o", tmp_path / "m.json", "--verbose")
    assert res.exit_code == 0, res.output
    assert res.output.startswith("frf fit (its columns are a frequency response)")
    assert "orders tried" in res.output and "*     0     3" in res.output
    assert "next: fit-hysteresis on a sine recording" in res.output
    doc = json.loads((tmp_path / "m.json").read_text())["axes"]["y"]
    assert "hysteresis" not in doc
    dyn = doc["dynamics"]
    assert dyn["static_gain"] == pytest.approx(2.6, rel=0.01) and "sample_time" not in dyn and not dyn["sampled"]
    assert dyn["delay_s"] == pytest.approx(d.delay_s, abs=0.05 * TS)
    text = " ".join(run("fit-dynamics", "--help").output.split())
    assert "piecewise constant with at most 50 steps is a step recording" in text
    assert "--kind" in text and "--delay" in text and "--verbose" in text


def test_an_frf_model_alone_says_what_to_fit_next(stage_files, tmp_path):
    model = tmp_path / "m.json"
    assert run("fit-dynamics", stage_files["frf"], "--axis", "y", "-o", model, "--sample-time", TS).exit_code == 0
    assert run("fit-dynamics", stage_files["frf"], "--axis", "z", "-o", model, "--sample-time", TS).exit_code == 0
    for args in (["synth-imc", model, "--settling-time", 0.02, "-o", tmp_path / "c.json"],
                 ["validate", stage_files["truth"].parent / "nothing.json", "--model", model]):
        res = run(*args)
        assert res.exit_code == 2, res.output
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.output
    res = run("synth-imc", model, "--settling-time", 0.02, "-o", tmp_path / "c.json")
    assert "no hysteresis for axis y" in res.stderr and "fit-hysteresis on a sine recording" in res.stderr
    assert "dynamics already in the model" in res.stderr and not (tmp_path / "c.json").exists()
    from piezo_ident.simulate.validate import build_plant

    with pytest.raises(Exception, match="no hysteresis for axis y.*fit-hysteresis on a sine recording"):
        build_plant(json.loads(model.read_text()), TS)


def test_the_kind_can_be_forced_and_mixed_kinds_are_refused(stage_files, tmp_path):
    model = tmp_path / "m.json"
    res = run("fit-dynamics", stage_files["step"], "--axis", "y", "-o", model, "--kind", "frf")
    assert res.exit_code == 2 and "Frequency response" in res.stderr and not model.exists()
    res = run("fit-dynamics", stage_files["step"], stage_files["prbs"], "--axis", "y", "-o", model)
    assert res.exit_code == 2 and "different kinds" in res.stderr and "--kind" in res.stderr
    res = run("fit-dynamics", stage_files["frf"], stage_files["step"], "--axis", "y", "-o", model)
    assert res.exit_code == 2 and "one frequency-response file" in res.stderr
    res = run("fit-dynamics", stage_files["prbs"], stage_files["prbs"], "--axis", "y", "-o", model)
    assert res.exit_code == 2 and "takes one recording" in res.stderr
    assert not model.exists()
    # the step recording forced through the broadband fit: one step is rich enough for a fit of its own
    res = run("fit-dynamics", stage_files["step"], "--axis", "y", "-o", model, "--kind", "broadband", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["kind"] == "broadband"


def _frf_file(path: Path, f, mag, phase_deg, coh=None) -> Path:
    cols, head = [f, mag, phase_deg], "f,mag,phase_deg"
    if coh is not None:
        cols.append(coh)
        head += ",coherence"
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=head, comments="", fmt="%.10g")
    return path


def _csv(path: Path, u, y) -> Path:
    t = np.arange(u.size) * TS
    np.savetxt(path, np.column_stack([t, u, np.zeros_like(u), y, np.zeros_like(u)]), delimiter=",",
               header="t,u_y,u_z,y,z", comments="", fmt="%.9g")
    return path


def test_bad_input_is_one_sentence_exit_2_and_no_file(stage_files, tmp_path):
    from scipy.signal import lfilter

    from piezo_ident.models.dynamics import Dynamics

    f = np.geomspace(10, 2000, 60)
    mag, ph = 3.0 / np.sqrt(1 + (f / 100) ** 2), -np.degrees(np.arctan(f / 100))
    swapped = f.copy()
    swapped[[20, 21]] = swapped[[21, 20]]
    neg = mag.copy()
    neg[7] = -0.1
    coh = np.full(f.size, 0.99)
    coh[12] = 1.2
    few = np.geomspace(10, 2000, 6)
    # a two-tone multisine: 2 lines carry 4 parameters, not the 6 of 0 zeros and 4 poles (with K and the delay)
    n = 4000
    t = np.arange(n) * TS
    u = np.sin(2 * np.pi * 50 * t) + np.sin(2 * np.pi * 400 * t)
    b, a = Dynamics([], [-300.0, -2000.0]).sensor_tf(TS)
    y = 3 * lfilter(b, a, u) + 0.005 * np.random.default_rng(0).standard_normal(n)
    tones = _csv(tmp_path / "tones.csv", u, y)
    # 40 samples after a step cannot carry 6 zeros and 6 poles (14 parameters, 5 samples each)
    us = np.where(np.arange(60) >= 20, 5.0, 0.0)
    short = _csv(tmp_path / "short.csv", us, 3 * lfilter(b, a, us) + 0.005 * np.random.default_rng(1).standard_normal(60))
    cases = [
        ([_frf_file(tmp_path / "order.csv", swapped, mag, ph)], "strictly increasing", "row"),
        ([_frf_file(tmp_path / "neg.csv", f, neg, ph)], "negative magnitude", "'mag'"),
        ([_frf_file(tmp_path / "coh.csv", f, mag, ph, coh)], "coherence above 1", "'coherence'"),
        ([_frf_file(tmp_path / "few.csv", few, 3 / (1 + few / 100), -np.degrees(np.arctan(few / 100))),
          "--zeros", "2", "--poles", "4"], "cannot carry", "points"),
        ([tones, "--zeros", "0", "--poles", "4"], "not rich enough", "frequencies"),
        ([short, "--zeros", "6", "--poles", "6"], "cannot support 6 zeros and 6 poles", "samples after the steps"),
    ]
    model = tmp_path / "model.json"
    for args, must, also in cases:
        res = run("fit-dynamics", *args, "--axis", "y", "-o", model)
        assert res.exit_code == 2, (args, res.output)
        assert res.stderr.startswith("Error: ") and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert "Traceback" not in res.output + res.stderr
        assert must in res.stderr and also in res.stderr, res.stderr
        assert not model.exists()


def test_the_paper_cantilever_comes_out_as_before():
    """Default orders on the paper's steps: 2/2 with the NMP zero on y, 2/2 complex zeros on z, 0/2 coupling;
    no delay (the output moves at the first sample after the step: no dead time)."""
    from piezo_ident.identify.dynamics import fit_axis_dynamics

    y = fit_axis_dynamics(DATASET / "step_y_10V.csv.gz", "y")
    z = fit_axis_dynamics(DATASET / "step_z_10V.csv.gz", "z")
    c = fit_axis_dynamics(DATASET / "step_y_10V.csv.gz", "z", from_axis="y")
    assert y.section["orders"] == {"zeros": 2, "poles": 2} and np.sum(y.dynamics.zeros.real > 0) == 1
    assert z.section["orders"] == {"zeros": 2, "poles": 2} and np.all(z.dynamics.zeros.imag != 0)
    assert c.section["orders"] == {"zeros": 0, "poles": 2}
    for fit in (y, z, c):
        assert fit.dynamics.delay_s == 0.0 and fit.kind == "step"
