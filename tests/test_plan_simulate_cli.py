"""Playing a plan on a simulated device, and the ``excite`` / ``simulate-plan`` commands (issue #14)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.errors import InputError, ModelError
from piezo_ident.identify.plan import design_plan
from piezo_ident.io.modelfile import write_json_atomic
from piezo_ident.io.plan import load_recordings, read_plan, write_plan
from piezo_ident.simulate.plan import simulate_plan
from piezo_ident.simulate.plant import paper_cantilever

REPO = Path(__file__).resolve().parents[1]
TRUTH = REPO / "datasets" / "paper-cantilever" / "truth.json"


def run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_bad_input(result, contains: str) -> None:
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr + result.stdout
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    assert contains in lines[0], lines[0]
    assert result.stdout == ""


@pytest.fixture
def short_plan_dir(tmp_path):
    d = tmp_path / "plan"
    write_plan(design_plan(duration="short", sample_time_s=1e-3), d)
    return d


# --------------------------------------------------------------------------- simulate_plan


def test_simulated_recordings_are_the_device_response_within_the_sensor_noise(short_plan_dir):
    device = paper_cantilever(sample_time_s=1e-3)
    res = simulate_plan(short_plan_dir, device, np.random.default_rng(3))
    plan = read_plan(short_plan_dir)
    recs = load_recordings(short_plan_dir, plan)                # every file now passes the recording check
    assert [Path(f).name for f in res.files] == [e.file for e in plan.experiments]
    e = plan.experiment("steps_y.csv")
    rec = recs[e.file]
    # the first step file starts from the truth's state: its noiseless response is the plant's own
    clean = device.simulate({"y": rec["u_y"], "z": rec["u_z"]})
    for ax in "yz":
        resid = rec[ax] - clean[ax]
        # noise of 20 nm plus the 10 nm quantisation: sqrt(0.02^2 + 0.01^2 / 12)
        assert np.std(resid) == pytest.approx(np.hypot(0.02, 0.01 / np.sqrt(12)), rel=0.1)
        assert abs(np.mean(resid)) < 0.004


def test_the_device_state_carries_from_one_file_to_the_next(short_plan_dir):
    res = simulate_plan(short_plan_dir, TRUTH, np.random.default_rng(0))
    files = [Path(f).name for f in res.files]
    for a, b in zip(files, files[1:]):
        for path, out in res.static_um[a].items():
            # both files rest at the operating voltage there: the hysteresis output continues across the gap
            assert res.static_um[b][path][0] == pytest.approx(out[-1], abs=1e-12), (a, b, path)
    # and the static output at the start is not the truth's zero state any more after a sweep
    assert res.static_um[files[-1]][("z", "z")][0] != 0.0


def test_simulate_plan_keeps_the_planned_columns(short_plan_dir):
    path = short_plan_dir / "broadband_z.csv"
    before = pd.read_csv(path, dtype=str)
    simulate_plan(short_plan_dir, TRUTH, np.random.default_rng(0))
    after = pd.read_csv(path, dtype=str)
    assert list(after.columns) == ["t", "u_y", "u_z", "y", "z"]
    pd.testing.assert_frame_equal(after[["t", "u_y", "u_z"]], before)


def test_a_unipolar_plan_plays_on_a_unipolar_device_from_rest():
    device = paper_cantilever(sample_time_s=1e-3)
    paths = {k: replace(p, hysteresis=replace(p.hysteresis, radii=p.hysteresis.radii * 5,
                                              weights=p.hysteresis.weights / 5))
             for k, p in device.paths.items()}
    device = replace(device, paths=paths, voltage_limits_v=(0.0, 100.0))
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "plan"
        write_plan(design_plan(voltage_limits=(0.0, 100.0), duration="short", sample_time_s=1e-3), d)
        res = simulate_plan(d, device, np.random.default_rng(1))
        rec = load_recordings(d)["steps_y.csv"]
        # at rest at 50 V before the file: the baseline is flat (no transient from a jump to 50 V)
        base = rec["y"][:150]
        assert np.std(base) < 0.03 and abs(np.mean(base[:20]) - np.mean(base[-20:])) < 0.02
        assert res.device.voltage_limits_v == (0.0, 100.0)


def test_a_plan_beyond_the_device_range_is_refused(tmp_path):
    d = tmp_path / "plan"
    write_plan(design_plan(voltage_limits=(-20.0, 20.0), duration="short", sample_time_s=1e-3), d)
    with pytest.raises(InputError, match=r"outside the device's voltage range \[-10, 10\] V"):
        simulate_plan(d, TRUTH)
    assert "y" not in pd.read_csv(d / "steps_y.csv", nrows=1).columns          # nothing written


def test_a_device_file_that_is_not_a_model_is_refused(short_plan_dir, tmp_path):
    with pytest.raises(ModelError, match="not a piezo-ident model"):
        simulate_plan(short_plan_dir, short_plan_dir / "plan.json")
    incomplete = json.loads(TRUTH.read_text())
    del incomplete["axes"]["z"]["dynamics"]
    write_json_atomic(tmp_path / "half.json", incomplete)
    with pytest.raises(ModelError, match="cannot serve as the simulated device"):
        simulate_plan(short_plan_dir, tmp_path / "half.json")
    with pytest.raises(InputError, match="does not exist"):
        simulate_plan(short_plan_dir, tmp_path / "missing.json")


# --------------------------------------------------------------------------- CLI


def test_excite_writes_the_default_plan_and_says_what_to_record(tmp_path):
    res = run(["excite", "-o", tmp_path / "p"])
    assert res.exit_code == 0, res.stderr
    assert "rig time" in res.stdout and "steps_y.csv" in res.stdout and "hysteresis_z_check.csv" in res.stdout
    assert len(list((tmp_path / "p").iterdir())) == 9
    res = run(["excite", "-o", tmp_path / "q", "--json", "--duration", "short", "--format", "mat"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["format"] == "mat" and summary["duration"] == "short"
    assert summary["total_duration_s"] <= 90 and len(summary["experiments"]) == 8
    assert all(Path(f).exists() for f in summary["files"])


def test_excite_with_unipolar_limits_and_one_axis(tmp_path):
    res = run(["excite", "-o", tmp_path / "p", "--voltage-limits", "0", "100", "--axes", "z", "--json",
               "--sample-time", "1e-3"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["operating_voltage"] == {"z": 50.0}          # a device of one axis, named z
    assert [e["file"] for e in summary["experiments"]] == ["steps_z.csv", "broadband_z.csv", "hysteresis_z.csv",
                                                           "hysteresis_z_check.csv"]
    for f in summary["files"][:-1]:
        frame = pd.read_csv(f)
        assert list(frame.columns) == ["t", "u_z"]
        assert frame["u_z"].min() >= 0.0 and frame["u_z"].max() <= 100.0


@pytest.mark.parametrize("args, contains", [
    (["--voltage-limits", "5", "1"], "LOW < HIGH"),
    (["--voltage-limits", "nan", "1"], "LOW < HIGH"),
    (["--sample-time", "0"], "sample time"),
    (["--sample-time", "0.5"], "sample time"),
    (["--sample-time", "1e-9"], "sample time"),
    (["--axes", "1x"], "axes"),
    (["--axes", "y,y"], "twice"),
    (["--axes", ","], "axes"),
    (["--duration", "fast"], "duration"),
    (["--duration", "100"], "scale"),
    (["--format", "xls"], "--format"),
])
def test_excite_refuses_bad_settings_and_writes_nothing(tmp_path, args, contains):
    res = run(["excite", "-o", tmp_path / "p"] + args)
    assert_bad_input(res, contains)
    assert list(tmp_path.iterdir()) == []


def test_excite_refuses_a_plan_dir_that_is_not_empty_and_leaves_it_alone(tmp_path):
    d = tmp_path / "p"
    assert run(["excite", "-o", d, "--duration", "short"]).exit_code == 0
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    assert_bad_input(run(["excite", "-o", d]), "not empty")
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    (tmp_path / "f").write_text("x")
    assert_bad_input(run(["excite", "-o", tmp_path / "f"]), "is a file")
    assert_bad_input(run(["excite", "-o", tmp_path / "no" / "p"]), "does not exist")


def test_simulate_plan_command(tmp_path):
    d = tmp_path / "p"
    assert run(["excite", "-o", d, "--duration", "short", "--sample-time", "1e-3"]).exit_code == 0
    res = run(["simulate-plan", d, "--device", TRUTH, "--seed", "4", "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["seed"] == 4 and len(summary["files"]) == 8
    assert summary["coupling_paths"] == ["y->z", "z->y"]
    load_recordings(d)
    res = run(["simulate-plan", d, "--device", TRUTH])
    assert res.exit_code == 0 and "played 8 files" in res.stdout


def test_simulate_plan_refuses_bad_input_and_leaves_the_files_alone(tmp_path):
    d = tmp_path / "p"
    assert run(["excite", "-o", d, "--duration", "short", "--sample-time", "1e-3"]).exit_code == 0
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    assert_bad_input(run(["simulate-plan", d, "--device", d / "plan.json"]), "not a piezo-ident model")
    assert_bad_input(run(["simulate-plan", d, "--device", tmp_path / "none.json"]), "does not exist")
    assert_bad_input(run(["simulate-plan", tmp_path / "nowhere", "--device", TRUTH]), "does not exist")
    (d / "steps_z.csv").write_text("t,u_y,u_z\n0,0,0\n0.001,0,0\n")
    before["steps_z.csv"] = (d / "steps_z.csv").read_bytes()
    assert_bad_input(run(["simulate-plan", d, "--device", TRUTH]), "steps_z.csv has 2 rows")
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    assert_bad_input(run(["simulate-plan", d]), "--device")
