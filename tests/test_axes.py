"""Axes named by the user (issue #20): names, recordings, plans of any number of axes, the N-axis device, MISO."""

from __future__ import annotations

import json
from dataclasses import replace

import jsonschema
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from hypothesis import given, settings, strategies as st

from _axes_plan_devices import multisine_realisations, renamed, stack, stage, write_records
from piezo_ident.cli.main import main
from piezo_ident.errors import FitError, InputError, ModelError
from piezo_ident.identify.plan import design_plan, write_experiment_plan
from piezo_ident.io.axes import AXIS_NAME, check_axis, parse_axes
from piezo_ident.io.plan import load_experiment, plan_schema, read_plan
from piezo_ident.io.recording import load_axis_data
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import Cantilever, paper_cantilever


def run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


# --------------------------------------------------------------------------- names

@settings(max_examples=60, deadline=None)
@given(st.lists(st.from_regex(r"\A[A-Za-z][A-Za-z0-9_]{0,6}\Z"), min_size=1, max_size=5, unique=True))
def test_any_list_of_distinct_names_is_axes_in_its_order(names):
    assert parse_axes(",".join(names)) == tuple(names) == parse_axes(names)
    assert all(check_axis(n) == n for n in names)


@pytest.mark.parametrize("bad", ["1x", "x-y", "", "u y", "é", "_a"])
def test_a_name_that_is_not_an_axis_name_is_refused(bad):
    assert not AXIS_NAME.fullmatch(bad)
    with pytest.raises(InputError, match="axis"):
        check_axis(bad)


def test_axes_given_twice_or_none_are_refused():
    with pytest.raises(InputError, match="twice"):
        parse_axes("a1,a2,a1")
    with pytest.raises(InputError, match="at least one"):
        parse_axes(" , ")


def test_a_recording_of_any_axis_name_is_read(tmp_path):
    path = tmp_path / "a1.csv"
    n = 200
    pd.DataFrame({"t": np.arange(n) * 1e-3, "u_a1 [mV]": np.linspace(0, 5000, n),
                  "a1 [nm]": np.linspace(0, 3000, n)}).to_csv(path, index=False)
    data = load_axis_data(path, "a1")
    assert data.input_col == "u_a1" and data.axis == "a1"
    assert data.input_v[-1] == pytest.approx(5.0) and data.output_um[-1] == pytest.approx(3.0)


# --------------------------------------------------------------------------- plans

def test_a_one_axis_plan_drives_and_holds_only_its_axis():
    plan = design_plan(axes="x")
    assert plan.axes == plan.inputs == ("x",) and len(plan.experiments) == 4
    assert all(set(e.inputs) == {"x"} for e in plan.experiments)
    assert {s for e in plan.experiments for s in e.fits + e.validates} == {"axes.x.dynamics", "axes.x.hysteresis"}
    assert all("coupling" not in e.purpose and "held:" not in e.purpose and "->" not in e.purpose
               for e in plan.experiments)
    assert plan.total_duration_s <= 90.0


def test_rig_time_grows_linearly_with_the_axes_within_90_s_each():
    totals = {n: design_plan(axes=[f"a{k}" for k in range(1, n + 1)]).total_duration_s for n in (1, 2, 3, 4)}
    for n, total in totals.items():
        assert total == pytest.approx(n * totals[1], rel=1e-12) and total <= 90.0 * n
    assert design_plan().total_duration_s == pytest.approx(totals[2], rel=1e-12)


def test_a_three_axis_plan_fits_every_cross_path_and_holds_the_other_inputs():
    plan = design_plan(axes="a1,a2,a3", voltage_limits={"a1": (-10, 10), "a2": (0, 100), "a3": (-5, 5)})
    assert plan.operating_voltage_v == {"a1": 0.0, "a2": 50.0, "a3": 0.0}
    steps = plan.experiment("steps_a2.csv")
    assert steps.fits == ("axes.a2.dynamics", "axes.a1.coupling.a2.dynamics", "axes.a3.coupling.a2.dynamics")
    assert np.all(steps.inputs["a1"] == 0.0) and np.all(steps.inputs["a3"] == 0.0)
    assert steps.inputs["a2"].min() >= 0.0 and steps.inputs["a2"].max() <= 100.0
    assert "U_a1, U_a3 held" in steps.purpose and "U_a2 -> a1 and U_a2 -> a3" in steps.purpose
    fitted = {s for e in plan.experiments for s in e.fits}
    assert len({s for s in fitted if "coupling" in s}) == 3 * 2 * 2          # N (N - 1) paths, two parts each


def test_a_three_axis_plan_on_disk(tmp_path):
    plan, files = write_experiment_plan(tmp_path / "p", axes="a1,a2,a3", duration=0.25, sample_time_s=1e-3)
    doc = json.loads(files[-1].read_text())
    jsonschema.validate(doc, plan_schema())
    assert list(doc["voltage_limits"]) == ["a1", "a2", "a3"]
    assert doc["units"] == {"t": "s", "u_a1": "V", "u_a2": "V", "u_a3": "V", "a1": "um", "a2": "um", "a3": "um"}
    assert "columns a1, a2 and a3" in doc["instructions"]
    assert list(pd.read_csv(files[0]).columns) == ["t", "u_a1", "u_a2", "u_a3"]
    read = read_plan(tmp_path / "p")
    assert read.inputs == ("a1", "a2", "a3")
    with pytest.raises(InputError, match="a1, a2 and a3"):
        load_experiment(tmp_path / "p", read, read.experiments[0])        # no measurement yet


def test_excite_takes_any_axis_names(tmp_path):
    res = run(["excite", "-o", tmp_path / "p", "--axes", "a1,a2,a3", "--duration", "short", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["axes"] == ["a1", "a2", "a3"] and len(summary["experiments"]) == 12
    assert summary["total_duration_s"] <= 3 * 90


def test_a_subset_can_still_be_driven():
    plan = design_plan(drive="z")
    assert plan.inputs == ("y", "z") and plan.axes == ("z",)
    assert all(np.all(e.inputs["y"] == 0.0) for e in plan.experiments)


# --------------------------------------------------------------------------- the device

def test_a_device_round_trips_through_its_model():
    dev = renamed(stage(), {"x": "a1", "y": "a2", "z": "a3"})
    back = Cantilever.from_model(dev.to_model())
    assert back.axes == ("a1", "a2", "a3") and set(back.paths) == set(dev.paths)
    u = {a: np.sin(np.arange(800) / (20.0 + 7 * k)) for k, a in enumerate(dev.axes)}
    assert all(np.allclose(dev.simulate(u)[a], back.simulate(u)[a], rtol=0, atol=1e-12) for a in dev.axes)


def test_a_device_refuses_a_path_to_an_axis_it_lacks():
    s = stack()
    with pytest.raises(ModelError, match="a path from q to x but its axes are x"):
        Cantilever(paths={**s.paths, ("q", "x"): s.paths[("x", "x")]})


def test_simulate_plan_refuses_a_plan_for_other_axes(tmp_path):
    from piezo_ident.simulate.plan import simulate_plan

    write_experiment_plan(tmp_path / "p", axes="y", duration=0.25, sample_time_s=1e-3)
    with pytest.raises(InputError, match="excite --axes x"):
        simulate_plan(tmp_path / "p", stack())


# --------------------------------------------------------------------------- MISO

def _linear(dev: Cantilever) -> Cantilever:
    return replace(dev, paths={k: replace(p, hysteresis=PIModel(radii=[0.0], weights=[p.hysteresis.weights.sum()]))
                               for k, p in dev.paths.items()})


def _two_inputs() -> Cantilever:
    """Two axes of the stage (x and y and their cross paths), linear: what a joint fit must recover exactly."""
    s = _linear(stage())
    return replace(s, paths={k: p for k, p in s.paths.items() if "z" not in k},
                   noise_std_um={"x": 0.02, "y": 0.02}, axes=None)


@pytest.mark.slow   # two joint fits of 2-input records: 20-60 s on a loaded machine
def test_the_joint_fit_recovers_every_path_of_a_linear_device():
    from piezo_ident.identify.dynamics.miso import fit_miso

    dev = _two_inputs()
    recs = multisine_realisations(dev, 4, seed=5, periods=3)
    for o in dev.axes:
        fit = fit_miso([(u, m[o]) for u, m in recs[:3]], o, dev.sample_time_s)
        for i, est in fit.paths.items():
            k_true = float(dev.paths[(i, o)].hysteresis.weights.sum())
            assert abs(est.static_gain - k_true) <= 4 * est.static_gain_std, (i, o, est.static_gain, k_true)
        u, m = recs[3]
        e = m[o] - fit.predict(u)
        # the held-out realisation within 5 % of the sensor noise (the model's own error is far smaller)
        assert np.std(e) <= 1.05 * dev.noise_std_um[o]


def test_the_joint_fit_refuses_one_moving_input_and_identical_inputs(tmp_path):
    from piezo_ident.identify.dynamics.miso import fit_miso, fit_miso_files

    dev = _two_inputs()
    u, m = multisine_realisations(dev, 1, seed=2, periods=2)[0]
    with pytest.raises(InputError, match="two moving inputs"):
        fit_miso([({"x": u["x"]}, m["x"])], "x", dev.sample_time_s)
    same = {"x": u["x"], "y": u["x"]}
    with pytest.raises(FitError, match="told apart"):
        fit_miso([(same, dev.simulate(same, np.random.default_rng(0))["x"])], "x", dev.sample_time_s)
    files = write_records([({"x": u["x"], "y": np.zeros_like(u["x"])}, m)], tmp_path)
    with pytest.raises(InputError, match="several moving inputs"):
        fit_miso_files(files, "x")


def test_fit_dynamics_chooses_the_joint_fit_only_when_several_inputs_move(tmp_path):
    from piezo_ident.identify.dynamics.miso import joint_fit_wanted

    dev = _two_inputs()
    u, m = multisine_realisations(dev, 1, seed=2, periods=2)[0]
    both = write_records([(u, m)], tmp_path, "both")
    one = write_records([({"x": u["x"], "y": np.zeros_like(u["x"])}, m)], tmp_path, "one")
    assert joint_fit_wanted(both) and not joint_fit_wanted(one)
    assert not joint_fit_wanted(both, from_axis="y") and not joint_fit_wanted(both, kind="step")
    res = run(["fit-dynamics", *both, "--axis", "x", "-o", tmp_path / "m.json", "--validate", both[0]])
    assert res.exit_code == 2 and "--validate" in res.stderr and not (tmp_path / "m.json").exists()


def test_fit_dynamics_refuses_an_axis_that_is_no_name(tmp_path):
    res = run(["fit-dynamics", tmp_path / "x.csv", "--axis", "1x", "-o", tmp_path / "m.json"])
    assert res.exit_code == 2 and "axis name" in res.output


@pytest.mark.slow   # a joint fit of 3-input records through the CLI: 20-60 s
def test_fit_dynamics_fits_every_path_into_a_named_axis_jointly(tmp_path):
    dev = renamed(_linear(stage()), {"x": "a1", "y": "a2", "z": "a3"})
    files = write_records(multisine_realisations(dev, 3, seed=7, periods=2), tmp_path)
    res = run(["fit-dynamics", *files, "--axis", "a2", "-o", tmp_path / "m.json", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "m.json").read_text())
    sec = doc["axes"]["a2"]
    assert set(sec["coupling"]) == {"a1", "a3"} and sec["dynamics"]["fit"]["kind"] == "miso"
    for i in ("a1", "a3"):
        d = sec["coupling"][i]["dynamics"]
        k_true = float(dev.paths[(i, "a2")].hysteresis.weights.sum())
        assert abs(d["static_gain"] - k_true) <= 4 * d["static_gain_std"]
    assert json.loads(res.stdout)["inputs"] == ["a1", "a2", "a3"]
