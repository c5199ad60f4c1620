"""PLAN_DIR on disk (issue #14): plan.json and its schema, the experiment files, and the checks of a recording."""

from __future__ import annotations

import json
import os

import jsonschema
import numpy as np
import pandas as pd
import pytest

from piezo_ident.errors import InputError
from piezo_ident.identify.plan import design_plan, write_experiment_plan
from piezo_ident.io import plan as plan_io
from piezo_ident.io.plan import (inputs_checksum, load_experiment, load_recordings, plan_schema, read_plan,
                                 write_outputs, write_plan)
from piezo_ident.io.recording import read_recording


@pytest.fixture(scope="module")
def short_plan():
    return design_plan(duration="short", sample_time_s=1e-3)


@pytest.fixture
def plan_dir(tmp_path, short_plan):
    d = tmp_path / "plan"
    write_plan(short_plan, d)
    return d


def _record(path, plan, exp, *, y=None, z=None):
    """What a user does: add measured y and z columns to the file (here: any numbers of the right length)."""
    n = exp.n_samples
    write_outputs(path, {"y": np.linspace(0, 1, n) if y is None else y, "z": np.zeros(n) if z is None else z})


def test_plan_json_is_the_contract_document_and_matches_the_schema(plan_dir, short_plan):
    doc = json.loads((plan_dir / "plan.json").read_text())
    jsonschema.Draft202012Validator(plan_schema()).validate(doc)
    assert doc["schema"] == "piezo-ident/plan" and doc["version"] == 1
    assert doc["sample_time"] == 1e-3
    assert doc["voltage_limits"] == {"y": [-10.0, 10.0], "z": [-10.0, 10.0]}
    assert [e["file"] for e in doc["experiments"]] == [e.file for e in short_plan.experiments]
    for e, planned in zip(doc["experiments"], short_plan.experiments):
        assert e["purpose"] and e["duration_s"] == pytest.approx(planned.duration_s)
        assert e["fits"] or e["validates"]
        assert e["inputs_sha256"] == inputs_checksum(planned.inputs["y"], planned.inputs["z"])
    assert doc["total_duration_s"] == pytest.approx(short_plan.total_duration_s)
    assert sorted(p.name for p in plan_dir.iterdir()) == sorted([e.file for e in short_plan.experiments] + ["plan.json"])


def test_experiment_files_hold_exactly_the_planned_inputs(plan_dir, short_plan):
    for e in short_plan.experiments:
        frame = pd.read_csv(plan_dir / e.file)
        assert list(frame.columns) == ["t", "u_y", "u_z"]
        assert len(frame) == e.n_samples
        np.testing.assert_array_equal(frame["u_y"].to_numpy(), e.inputs["y"])
        np.testing.assert_array_equal(frame["u_z"].to_numpy(), e.inputs["z"])
        rec = read_recording(plan_dir / e.file)          # the project's own reader: uniform, at the plan's rate
        assert rec.sample_time_s == pytest.approx(1e-3, rel=1e-9)


def test_read_plan_gives_back_the_plan(plan_dir, short_plan):
    back = read_plan(plan_dir)
    assert back.sample_time_s == short_plan.sample_time_s
    assert back.voltage_limits_v == short_plan.voltage_limits_v
    assert back.operating_voltage_v == short_plan.operating_voltage_v
    assert [(e.file, e.kind, e.axis, e.fits, e.validates, e.n_samples, e.inputs_sha256) for e in back.experiments] == [
        (e.file, e.kind, e.axis, e.fits, e.validates, e.n_samples, e.inputs_sha256) for e in short_plan.experiments]
    assert back.total_duration_s == pytest.approx(short_plan.total_duration_s)


def test_a_recorded_file_is_accepted_and_its_outputs_read_in_um(plan_dir, short_plan):
    e = short_plan.experiments[0]
    _record(plan_dir / e.file, short_plan, e)
    rec = load_experiment(plan_dir, read_plan(plan_dir), e)
    assert rec["y"][-1] == pytest.approx(1.0)
    # a rig that writes its own time stamps, more digits and the output in nm is still the plan's recording
    frame = pd.read_csv(plan_dir / e.file)
    frame["t"] += 12.5
    frame["y [nm]"] = frame.pop("y") * 1000.0
    frame.to_csv(plan_dir / e.file, index=False, float_format="%.10f")
    rec = load_experiment(plan_dir, read_plan(plan_dir), e)
    assert rec["y"][-1] == pytest.approx(1.0)


def _refused(plan_dir, exp, match):
    with pytest.raises(InputError, match=match) as info:
        load_experiment(plan_dir, read_plan(plan_dir), exp)
    assert exp.file in str(info.value)
    return str(info.value)


def test_a_file_without_outputs_is_refused(plan_dir, short_plan):
    e = short_plan.experiments[0]
    _refused(plan_dir, e, "no column 'y'")
    write_outputs(plan_dir / e.file, {"y": np.zeros(e.n_samples)})
    _refused(plan_dir, e, "no column 'z'")


@pytest.mark.parametrize("edit, match", [
    (lambda f: f.iloc[:-1], "rows but the plan wrote"),                                  # cut
    (lambda f: f.iloc[::2].reset_index(drop=True), "rows but the plan wrote"),             # resampled
    (lambda f: pd.concat([f, f.iloc[-5:].assign(t=f["t"].iloc[-1] + 1e-3 * np.arange(1, 6))]),
     "rows but the plan wrote"),                                                            # extended
    (lambda f: f.assign(t=f["t"] * 1.5), "sample time"),                                    # wrong time column
    (lambda f: f.assign(u_y=f["u_y"].where(f.index != 40, f["u_y"] + 0.001)), "data row 41"),   # another input
    (lambda f: f.assign(u_y=f["u_z"], u_z=f["u_y"]), "inputs u_y, u_z are not the ones"),   # columns swapped
])
def test_a_recording_that_is_not_the_planned_one_is_refused(plan_dir, short_plan, edit, match):
    e = short_plan.experiments[0]
    _record(plan_dir / e.file, short_plan, e)
    path = plan_dir / e.file
    edit(pd.read_csv(path, dtype=float)).to_csv(path, index=False)
    # the design is at hand (the planned inputs): the first differing row is named
    with pytest.raises(InputError, match=match) as info:
        load_experiment(plan_dir, short_plan, e)
    assert e.file in str(info.value)
    # read from disk (no signals): the checksum still catches it
    _refused(plan_dir, e, match.split(" data row")[0] if "row 41" in match else match)


def test_inputs_rounded_to_fewer_digits_than_printed_are_refused(plan_dir, short_plan):
    e = next(x for x in short_plan.experiments if x.kind == "hysteresis")
    _record(plan_dir / e.file, short_plan, e)
    path = plan_dir / e.file
    pd.read_csv(path).to_csv(path, index=False, float_format="%.3f")
    _refused(plan_dir, e, "not the ones the plan wrote")


def test_a_missing_file_is_refused(plan_dir, short_plan):
    e = short_plan.experiments[2]
    (plan_dir / e.file).unlink()
    _refused(plan_dir, e, "missing")
    with pytest.raises(InputError, match="missing"):
        load_recordings(plan_dir)


def test_write_outputs_keeps_the_other_columns_byte_for_byte(plan_dir, short_plan):
    e = short_plan.experiments[1]
    path = plan_dir / e.file
    before = path.read_text().splitlines()
    write_outputs(path, {"y": np.full(e.n_samples, 1.25), "z": np.full(e.n_samples, -0.5)})
    write_outputs(path, {"y": np.full(e.n_samples, 2.5), "z": np.full(e.n_samples, -1.0)})   # replaced, not added
    after = path.read_text().splitlines()
    assert after[0] == before[0] + ",y,z"
    assert all(a == b + ",2.50000,-1.00000" for a, b in zip(after[1:], before[1:]))
    with pytest.raises(InputError, match="rows"):
        write_outputs(path, {"y": np.zeros(3)})


def test_mat_plans_round_trip(tmp_path):
    plan, files = write_experiment_plan(tmp_path / "mat", fmt="mat", duration="short", sample_time_s=1e-3)
    assert all(f.suffix == ".mat" for f in files[:-1]) and files[-1].name == "plan.json"
    back = read_plan(tmp_path / "mat")
    assert json.loads(files[-1].read_text())["format"] == "mat"
    e = back.experiments[0]
    rec = load_experiment(tmp_path / "mat", back, e, require_outputs=False)
    np.testing.assert_array_equal(rec["u_y"], plan.experiments[0].inputs["y"])
    write_outputs(tmp_path / "mat" / e.file, {"y": np.ones(e.n_samples), "z": np.zeros(e.n_samples)})
    rec = load_experiment(tmp_path / "mat", back, e)
    assert np.all(rec["y"] == 1.0)


def test_uncompressed_mat_plan_holds_the_same_signals_and_is_compressed_by_simulate_plan(tmp_path):
    # the demo writes its plan uncompressed (simulate-plan rewrites every file at once, compressed)
    plan, packed = write_experiment_plan(tmp_path / "packed", fmt="mat", duration="short", sample_time_s=1e-3)
    _, loose = write_experiment_plan(tmp_path / "loose", fmt="mat", compress=False, duration="short",
                                     sample_time_s=1e-3)
    e = plan.experiments[0]
    a = load_experiment(tmp_path / "packed", read_plan(tmp_path / "packed"), e, require_outputs=False)
    b = load_experiment(tmp_path / "loose", read_plan(tmp_path / "loose"), e, require_outputs=False)
    for col in ("t", "u_y", "u_z"):
        np.testing.assert_array_equal(a[col], b[col])
    loose_size = loose[0].stat().st_size
    assert loose_size > 2 * packed[0].stat().st_size
    write_outputs(loose[0], {"y": np.zeros(e.n_samples), "z": np.zeros(e.n_samples)})
    assert loose[0].stat().st_size < loose_size            # written back compressed, with two more columns
    e1, size1 = plan.experiments[1], loose[1].stat().st_size
    write_outputs(loose[1], {"y": np.ones(e1.n_samples), "z": np.zeros(e1.n_samples)}, compress=False)
    assert loose[1].stat().st_size > size1                  # uncompressed, two more columns
    rec = load_experiment(tmp_path / "loose", read_plan(tmp_path / "loose"), plan.experiments[1])
    assert np.all(rec["y"] == 1.0)


def test_excite_refuses_a_directory_that_is_not_empty_or_a_file(tmp_path, short_plan):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "old.csv").write_text("t\n0\n")
    with pytest.raises(InputError, match="not empty"):
        write_plan(short_plan, tmp_path / "full")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is a file"):
        write_plan(short_plan, tmp_path / "file")
    with pytest.raises(InputError, match="does not exist"):
        write_plan(short_plan, tmp_path / "no" / "such")
    (tmp_path / "empty").mkdir()
    write_plan(short_plan, tmp_path / "empty")                  # an empty directory is fine
    assert (tmp_path / "empty" / "plan.json").exists()


def test_a_failed_write_leaves_nothing_behind(tmp_path, short_plan, monkeypatch):
    calls = []
    real = plan_io.write_bytes_atomic

    def failing(path, data):
        calls.append(path)
        if len(calls) == 3:
            raise InputError(f"cannot write {path}: No space left on device")
        real(path, data)

    monkeypatch.setattr(plan_io, "write_bytes_atomic", failing)
    with pytest.raises(InputError, match="No space left"):
        write_plan(short_plan, tmp_path / "plan")
    assert list(tmp_path.iterdir()) == []                      # no PLAN_DIR, no staging directory


def _doc(plan_dir):
    return json.loads((plan_dir / "plan.json").read_text())


@pytest.mark.parametrize("change, match", [
    (lambda d: d.update(schema="piezo-ident/model"), "not a piezo-ident plan"),
    (lambda d: d.update(version=2), "version 2"),
    (lambda d: d.update(sample_time=-1), "schema at sample_time"),
    (lambda d: d["experiments"][0].update(file="../../etc/passwd.csv"), "schema at experiments/0/file"),
    (lambda d: d["experiments"][0].pop("inputs_sha256"), "schema at experiments/0"),
    (lambda d: d["experiments"][1].update(file=d["experiments"][0]["file"]), "twice"),
    (lambda d: d["voltage_limits"].update(y=[5.0, 1.0]), "low < high"),
    (lambda d: d["experiments"][0].update(fits=["axes.y.dynamic"]), "schema at experiments/0/fits/0"),
    (lambda d: d["experiments"][0].update(fits=["axes.q.dynamics"]), "names the axis q but gives no voltage"),
    (lambda d: d["experiments"][0].update(fits=["axes.y.coupling.q.dynamics"]), "names the axis q"),
    (lambda d: d["voltage_limits"].update({"1q": [0, 1]}), "schema at voltage_limits"),
])
def test_a_damaged_plan_json_is_refused(plan_dir, change, match):
    doc = _doc(plan_dir)
    change(doc)
    (plan_dir / "plan.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=match):
        read_plan(plan_dir)


def test_a_missing_plan_is_refused(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_plan(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="has no plan.json: it is not an experiment plan"):
        read_plan(tmp_path / "empty")


def test_staging_directory_gets_normal_permissions(tmp_path, short_plan):
    write_plan(short_plan, tmp_path / "p")
    mode = os.stat(tmp_path / "p").st_mode & 0o777
    assert mode == 0o777 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
