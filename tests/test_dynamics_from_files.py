"""fit_axis_dynamics: the file layer of the dynamics fit (what fit-dynamics and the pipeline call)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import piezo_ident.identify.dynamics.from_files as from_files
from piezo_ident.errors import InputError, ModelError
from piezo_ident.identify.dynamics import AxisDynamicsFit, fit_axis_dynamics, fit_step_dynamics
from piezo_ident.io.modelfile import name_sources
from piezo_ident.io.recording import load_axis_data

DATASET = Path(__file__).resolve().parents[1] / "datasets" / "paper-cantilever"
STEP_Y = DATASET / "step_y_10V.csv.gz"
STEP_Z = DATASET / "step_z_10V.csv.gz"


def test_the_file_layer_fits_what_the_array_layer_fits():
    # same numbers as reading the file and calling the numerical fit directly (the CLI's old glue)
    fit = fit_axis_dynamics(str(STEP_Z), "z", validate_paths=[STEP_Z])
    direct = fit_step_dynamics([load_axis_data(STEP_Z, "z")], validate=[load_axis_data(STEP_Z, "z")])
    assert isinstance(fit, AxisDynamicsFit)
    # the file layer names the recordings by their file names (provenance, issue #11) and records the input
    # range they covered (synth-imc and validate compare it with the voltage limits); the rest is the same
    assert fit.section["source"] == [STEP_Z.name] and {s["source"] for s in fit.section["steps"]} == {STEP_Z.name}
    assert json.dumps(fit.section, allow_nan=False) == json.dumps(
        dict(name_sources(direct.section), input_range_v=[0.0, 10.0]), allow_nan=False)
    assert fit.axis == "z" and fit.from_axis is None and fit.where == "axes.z.dynamics"
    assert fit.summary == dict(direct.summary, axis="z", from_axis=None)      # no model file given: none named
    assert fit.text() == direct.text() and "validation: fit" in fit.text()
    assert [d.source for d in fit.data] == [str(STEP_Z)] and len(fit.validation_data) == 1


def test_a_coupling_path_and_a_from_axis_equal_to_the_axis():
    cross = fit_axis_dynamics([STEP_Y], "z", from_axis="y", model_path="unused.json")
    assert cross.from_axis == "y" and cross.where == "axes.z.coupling.y.dynamics"
    assert cross.section["order_selection"]["criterion"] == "BIC"           # orders chosen as for a cross path
    assert cross.summary["model"] == "unused.json" and cross.summary["from_axis"] == "y"
    assert cross.data[0].input_col == "u_y" and cross.data[0].output_col == "z"
    direct = fit_axis_dynamics([STEP_Z, STEP_Z], "z", from_axis="z", n_zeros=2, n_poles=2)
    assert direct.from_axis is None and direct.where == "axes.z.dynamics"
    assert direct.summary["n_steps"] == 2 and direct.section["order_selection"]["forced"] is True


def test_bad_files_are_refused_before_fitting(tmp_path, monkeypatch):
    def no_fit(*args, **kwargs):
        raise AssertionError("fitted before the files were checked")

    monkeypatch.setattr(from_files, "fit_step_dynamics", no_fit)
    foreign = tmp_path / "foreign.json"
    foreign.write_text('{"something": "else"}')
    with pytest.raises(ModelError, match="not a piezo-ident model"):
        fit_axis_dynamics(STEP_Y, "y", model_path=foreign)
    with pytest.raises(InputError, match="does not exist"):
        fit_axis_dynamics([STEP_Y, tmp_path / "missing.csv"], "y")
    with pytest.raises(InputError, match="does not exist"):
        fit_axis_dynamics(STEP_Y, "y", validate_paths=[tmp_path / "missing.csv"])
    with pytest.raises(InputError, match="at least one step recording"):
        fit_axis_dynamics([], "y")
    with pytest.raises(InputError, match="no column 'u_x'"):        # any name is an axis: not this file's
        fit_axis_dynamics(STEP_Y, "x")
    with pytest.raises(InputError, match="'1x'"):
        fit_axis_dynamics(STEP_Y, "1x")
