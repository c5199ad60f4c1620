"""``piezo-ident fit-all``: every fit of a recorded plan, in order, into one MODEL.json (issue #14, phase 2).

A quarter-length plan (``duration=0.25``, 35 s of rig time) played on the embedded device, fitted once, and
a quarter-length plan driving z alone for the tests that change files, keep these fast; the full default
plan on the embedded and made-up devices is ``test_plan_identification.py`` (slow).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.errors import InputError, ModelError
from piezo_ident.identify.fit_all import fit_plan
from piezo_ident.identify.plan import write_experiment_plan
from piezo_ident.io.plan import read_plan
from piezo_ident.simulate.plan import simulate_plan, static_map_error
from piezo_ident.simulate.plant import paper_cantilever

REPO = Path(__file__).resolve().parents[1]
TRUTH = REPO / "datasets" / "paper-cantilever" / "truth.json"
NOISE_UM = float(np.hypot(0.02, 0.01 / np.sqrt(12)))       # 20 nm sensor noise and the 10 nm quantum


def run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_bad_input(result, contains: str) -> None:
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr + result.stdout
    errors = [line for line in result.stderr.strip().splitlines() if line.startswith("Error: ")]
    assert len(errors) == 1, result.stderr
    assert contains in errors[0], errors[0]
    assert result.stdout == ""


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A recorded quarter-length plan (its files untouched by the tests: copy it before changing anything)."""
    d = tmp_path_factory.mktemp("fit_all") / "plan"
    write_experiment_plan(d, duration=0.25)
    sim = simulate_plan(d, TRUTH, np.random.default_rng(3))
    return d, sim


@pytest.fixture(scope="module")
def fitted(recorded, tmp_path_factory):
    """fit-all --json --plot on the recorded plan, and the same fit through the library."""
    d, sim = recorded
    work = tmp_path_factory.mktemp("fit_all_model")
    res = run(["fit-all", d, "-o", work / "model.json", "--json", "--plot", work / "figs"])
    return d, sim, work / "model.json", res, work / "figs"


@pytest.fixture(scope="module")
def recorded_z(tmp_path_factory):
    """A recorded quarter-length plan driving U_z alone (four files, two paths)."""
    d = tmp_path_factory.mktemp("fit_all_z") / "plan"
    write_experiment_plan(d, duration=0.25, drive=("z",))
    simulate_plan(d, TRUTH, np.random.default_rng(5))
    return d


@pytest.fixture
def copy_of(recorded, tmp_path):
    d, _ = recorded
    target = tmp_path / "plan"
    shutil.copytree(d, target)
    return target


@pytest.fixture
def copy_of_z(recorded_z, tmp_path):
    target = tmp_path / "plan_z"
    shutil.copytree(recorded_z, target)
    return target


@pytest.mark.slow  # fit-all --plot on a quarter-length plan: 15-40 s
def test_fit_all_fits_every_path_and_writes_one_model(fitted):
    d, sim, model, res, _ = fitted
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["complete"] is True and summary["missing"] == []
    doc = json.loads(model.read_text())
    for ax in "yz":
        other = "z" if ax == "y" else "y"
        sec = doc["axes"][ax]
        assert {"hysteresis", "dynamics"} <= set(sec) and sec["voltage_limits"] == [-10.0, 10.0]
        assert {"hysteresis", "dynamics"} <= set(sec["coupling"][other])
        # the direct path's initial state rests at the operating voltage (0 V here), its inverse recomputed
        assert sec["hysteresis"]["initial_state"] == [0.0] * len(sec["hysteresis"]["radii"])
        assert sec["hysteresis"]["validation"]["source"] == f"hysteresis_{ax}_check.csv"
        assert sec["dynamics"]["broadband_check"]["file"] == f"broadband_{ax}.csv"
    assert doc["plan_fit"]["paths"]["U_y -> z"]["dynamics"] == "steps_y.csv"
    # provenance by name: the plan folder's name, the files' names, never a path of this machine
    assert doc["plan_fit"]["plan_dir"] == "plan"
    text = model.read_text()
    assert str(d.parent) not in text and str(d.resolve().parent) not in text
    paths = {p["path"]: p for p in summary["paths"]}
    assert set(paths) == {"y", "z", "U_y -> z", "U_z -> y"}


@pytest.mark.slow  # fit-all --plot on a quarter-length plan: 15-40 s
def test_each_fit_is_at_the_noise_and_the_static_map_is_the_device_s(fitted):
    d, sim, model, res, _ = fitted
    summary = json.loads(res.stdout)
    for p in summary["paths"]:
        # every fit leaves the sensor noise and nothing more (10 % for the estimate's own spread)
        assert p["dynamics"]["residual_rms_um"] <= 1.1 * NOISE_UM, p
        assert p["hysteresis"]["rms_error_um"] <= 1.1 * NOISE_UM, p
        assert p["hysteresis"]["validation"]["rms_error_um"] <= 1.1 * NOISE_UM, p


@pytest.mark.slow
def test_the_library_call_is_the_command_and_the_static_map_is_the_device_s(fitted, tmp_path):
    d, sim, model, res, _ = fitted
    # one process here (the command used two on a machine with two cores): the same fits, the same model
    fit = fit_plan(d, tmp_path / "again.json", workers=1)
    assert json.loads((tmp_path / "again.json").read_text())["axes"] == json.loads(model.read_text())["axes"]
    for path in fit.hysteresis:
        err = static_map_error(fit, sim, path)
        assert err["rms_pct"] <= 0.05, (path, err)


@pytest.mark.slow  # fit-all --plot on a quarter-length plan: 15-40 s
def test_the_broadband_check_agrees_with_the_step_fit(fitted):
    _, _, _, res, _ = fitted
    for p in json.loads(res.stdout)["paths"]:
        bb = p["broadband_check"]
        if p["input_axis"] != p["output_axis"]:
            assert bb is None                      # a cross path is too weak in a 10 % multisine
            continue
        # through the fitted hysteresis the gain is 1 within its deviation, D(jw) within 1 % of D(0)
        assert bb["agrees"] is True, bb
        assert abs(bb["gain"] - 1.0) <= 3 * bb["gain_std"] + 1e-3, bb
        assert bb["max_difference_pct"] <= 1.0, bb


@pytest.mark.slow  # fit-all --plot on a quarter-length plan: 15-40 s
def test_the_figures_are_written(fitted):
    _, _, _, res, figs = fitted
    names = sorted(p.name for p in figs.iterdir())
    assert "experiment_y.png" in names and "experiment_z.png" in names and "dynamics_yz_1.png" in names
    assert sorted(json.loads(res.stdout)["figures"]) == sorted(str(figs / n) for n in names)


def test_the_table_names_every_path_and_file(recorded_z, tmp_path):
    res = run(["fit-all", recorded_z, "-o", tmp_path / "m.json"])
    assert res.exit_code == 0, res.stderr
    for needle in ("U_z -> y", "steps_z.csv", "hysteresis_z_check.csv", "broadband check", "4 of 4 recordings",
                   f"wrote {tmp_path / 'm.json'}"):
        assert needle in res.stdout, needle
    assert "Traceback" not in res.stderr
    rows = [line for line in res.stdout.splitlines() if line.startswith(("z ", "U_z -> y "))]
    assert len(rows) == 5                     # z: dynamics, hysteresis, broadband; U_z -> y: dynamics, hysteresis


def test_an_existing_model_is_merged(recorded_z, tmp_path):
    d = recorded_z
    model = tmp_path / "m.json"
    doc = json.loads(TRUTH.read_text())
    doc["notes"] = "bench 3"
    doc["axes"]["y"]["sensor"]["custom"] = [1, 2]
    model.write_text(json.dumps(doc))
    res = run(["fit-all", d, "-o", model, "--json"])
    assert res.exit_code == 0, res.stderr
    out = json.loads(model.read_text())
    assert out["notes"] == "bench 3" and out["axes"]["y"]["sensor"]["custom"] == [1, 2]
    assert out["axes"]["z"]["hysteresis"]["source"] == "hysteresis_z.csv"     # replaced by the fit
    assert out["axes"]["y"]["hysteresis"] == doc["axes"]["y"]["hysteresis"]    # not driven by the plan: kept


# --------------------------------------------------------------------------- missing recordings


def test_a_missing_broadband_and_check_file_skip_their_fits_only(copy_of_z, tmp_path):
    (copy_of_z / "broadband_z.csv").unlink()
    (copy_of_z / "hysteresis_z_check.csv").unlink()
    res = run(["fit-all", copy_of_z, "-o", tmp_path / "m.json", "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["complete"] is True
    assert summary["missing"] == ["broadband_z.csv", "hysteresis_z_check.csv"]
    paths = {p["path"]: p for p in summary["paths"]}
    assert paths["z"]["broadband_check"] is None and paths["z"]["dynamics"] is not None
    assert paths["z"]["hysteresis"]["validation"] is None and paths["U_z -> y"]["hysteresis"]["validation"] is None
    assert any("broadband_z.csv is missing" in n for n in summary["notes"])
    assert any("hysteresis_z_check.csv is missing" in n for n in summary["notes"])


def test_a_missing_step_train_leaves_an_incomplete_model_and_exit_1(copy_of_z, tmp_path):
    (copy_of_z / "steps_z.csv").unlink()
    res = run(["fit-all", copy_of_z, "-o", tmp_path / "m.json", "--json"])
    assert res.exit_code == 1, res.stderr
    summary = json.loads(res.stdout)
    assert summary["complete"] is False
    doc = json.loads((tmp_path / "m.json").read_text())
    assert "dynamics" not in doc["axes"]["z"] and "hysteresis" in doc["axes"]["z"]     # fitted without D(s)
    assert "no dynamics for axis z" in res.stderr
    paths = {p["path"]: p for p in summary["paths"]}
    assert any("steps_z.csv is missing" in n for n in paths["z"]["notes"])
    assert any("without dynamics" in n for n in paths["z"]["notes"])


def test_no_recording_at_all_is_bad_input(copy_of, tmp_path):
    for f in copy_of.iterdir():
        if f.name != "plan.json":
            f.unlink()
    assert_bad_input(run(["fit-all", copy_of, "-o", tmp_path / "m.json"]), "none of the plan's recordings")
    assert not (tmp_path / "m.json").exists()


# --------------------------------------------------------------------------- bad input: exit 2, nothing written


def test_a_plan_dir_without_plan_json(tmp_path):
    (tmp_path / "p").mkdir()
    assert_bad_input(run(["fit-all", tmp_path / "p", "-o", tmp_path / "m.json"]), "has no plan.json")
    assert_bad_input(run(["fit-all", tmp_path / "nowhere", "-o", tmp_path / "m.json"]), "does not exist")
    assert not (tmp_path / "m.json").exists()


def test_a_recording_whose_inputs_differ_from_the_plan(copy_of, tmp_path):
    frame = pd.read_csv(copy_of / "hysteresis_y.csv", dtype=str)
    frame.loc[1000, "u_y"] = "1.234567"
    frame.to_csv(copy_of / "hysteresis_y.csv", index=False)
    model = tmp_path / "m.json"
    model.write_text(TRUTH.read_text())
    before = model.read_bytes()
    res = run(["fit-all", copy_of, "-o", model])
    assert_bad_input(res, "not the ones the plan wrote")
    assert "hysteresis_y.csv" in res.stderr
    assert model.read_bytes() == before                   # the existing model untouched


def test_a_recording_without_output_columns(copy_of, tmp_path):
    frame = pd.read_csv(copy_of / "steps_z.csv", dtype=str)
    frame.drop(columns=["z"]).to_csv(copy_of / "steps_z.csv", index=False)
    res = run(["fit-all", copy_of, "-o", tmp_path / "m.json"])
    assert_bad_input(res, "steps_z.csv")
    assert "'z'" in res.stderr
    assert not (tmp_path / "m.json").exists()


def test_a_plan_never_recorded(tmp_path):
    d = tmp_path / "p"
    write_experiment_plan(d, duration=0.25)
    assert_bad_input(run(["fit-all", d, "-o", tmp_path / "m.json"]), "no column 'y'")


def test_a_plan_whose_sample_time_differs_from_the_recordings(copy_of, tmp_path):
    doc = json.loads((copy_of / "plan.json").read_text())
    doc["sample_time"] = 4e-4
    (copy_of / "plan.json").write_text(json.dumps(doc))
    res = run(["fit-all", copy_of, "-o", tmp_path / "m.json"])
    assert_bad_input(res, "sample time of 0.0002 s but the plan's is 0.0004 s")
    assert "steps_y.csv" in res.stderr                   # the first file read
    assert not (tmp_path / "m.json").exists()


def test_a_cut_recording(copy_of, tmp_path):
    frame = pd.read_csv(copy_of / "broadband_z.csv", dtype=str)
    frame.iloc[:-10].to_csv(copy_of / "broadband_z.csv", index=False)
    res = run(["fit-all", copy_of, "-o", tmp_path / "m.json"])
    assert_bad_input(res, "cut, extended or resampled")
    assert "broadband_z.csv" in res.stderr
    assert not (tmp_path / "m.json").exists()


def test_a_resampled_recording(copy_of, tmp_path):
    # decimated by 2 (every other row, its time column kept): fewer rows than planned
    frame = pd.read_csv(copy_of / "steps_y.csv", dtype=str)
    frame.iloc[::2].to_csv(copy_of / "steps_y.csv", index=False)
    res = run(["fit-all", copy_of, "-o", tmp_path / "m.json"])
    assert_bad_input(res, "cut, extended or resampled")
    assert "steps_y.csv" in res.stderr
    # the same rows on another time base (a rig at 2.5 kHz): the sample time disagrees with the plan's
    frame = pd.read_csv(copy_of / "hysteresis_z.csv", dtype=str)
    frame["t"] = [f"{k * 4e-4:.6f}" for k in range(len(frame))]
    (copy_of / "steps_y.csv").unlink()
    frame.to_csv(copy_of / "hysteresis_z.csv", index=False)
    res = run(["fit-all", copy_of, "-o", tmp_path / "m.json"])
    assert_bad_input(res, "sample time of 0.0004 s but the plan's is 0.0002 s")
    assert "hysteresis_z.csv" in res.stderr
    assert not (tmp_path / "m.json").exists()


def test_a_foreign_model_file_is_refused_before_fitting(recorded, tmp_path):
    d, _ = recorded
    model = tmp_path / "m.json"
    model.write_text(json.dumps({"schema": "something/else"}))
    with pytest.raises(ModelError, match="not a piezo-ident model"):
        fit_plan(d, model)
    assert json.loads(model.read_text()) == {"schema": "something/else"}
    with pytest.raises(InputError, match="is a directory"):
        fit_plan(d, tmp_path)


# --------------------------------------------------------------------------- a cross path too weak to fit


def test_a_cross_path_below_the_noise_is_recorded_as_negligible(tmp_path):
    device = paper_cantilever()
    h = device.paths[("y", "z")].hysteresis
    # U_y -> z at 0.02 % of the range: 6 nm at 10 V, a third of the sensor noise
    paths = {**device.paths, ("y", "z"): replace(device.paths[("y", "z")], hysteresis=replace(h, weights=h.weights / 100))}
    device = replace(device, paths=paths)
    d = tmp_path / "plan"
    write_experiment_plan(d, duration=0.25, drive=("y",))
    simulate_plan(d, device, np.random.default_rng(0))
    res = run(["fit-all", d, "-o", tmp_path / "m.json", "--json"])
    assert res.exit_code == 0, res.stderr                  # only y is driven: complete without U_z paths
    doc = json.loads((tmp_path / "m.json").read_text())
    cross = doc["axes"]["z"]["coupling"]["y"]
    assert set(cross) == {"negligible"} and "noise" in cross["negligible"]["reason"]
    assert str(tmp_path) not in (tmp_path / "m.json").read_text()     # the reason names the file, not its path
    assert doc["plan_fit"]["paths"]["U_y -> z"]["negligible"] is True
    summary = json.loads(res.stdout)
    paths = {p["path"]: p for p in summary["paths"]}
    assert paths["U_y -> z"]["negligible"]["source"] == "steps_y.csv" and paths["U_y -> z"]["hysteresis"] is None
    assert set(paths) == {"y", "U_y -> z"}
    # every reader leaves the path out
    from piezo_ident.simulate.plant import Cantilever

    doc["axes"]["z"].update({k: v for k, v in json.loads(TRUTH.read_text())["axes"]["z"].items()
                             if k in ("hysteresis", "dynamics")})
    assert ("y", "z") not in Cantilever.from_model(doc).paths


@pytest.mark.slow
def test_fit_all_reads_compressed_and_mat_plans(tmp_path):
    for fmt in ("csv.gz", "mat"):
        d = tmp_path / fmt
        write_experiment_plan(d, duration=0.25, fmt=fmt, drive=("z",))
        simulate_plan(d, TRUTH, np.random.default_rng(1))
        assert {p.suffix for p in d.iterdir() if p.name != "plan.json"} == {".gz" if fmt == "csv.gz" else ".mat"}
        fit = fit_plan(d, tmp_path / f"{fmt}.json")
        assert fit.complete and set(fit.paths) == {("z", "z"), ("z", "y")}
        assert read_plan(d).experiments[0].file.endswith(fmt)
