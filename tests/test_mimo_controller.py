"""CONTROLLER.json version 2 (cross terms of a 2x2 IMC, contract section 3): format, checks, loop, exports.

The reference for every implementation is tests/_loop_reference.py: the contract's version-2 lines written
from its text alone (on the JSON lists, open loop: ``reference_replay``; with the 2-DOF plant:
``reference_loop``).  Tolerances: 1e-12 of the voltage range for the double implementations (the same
operations in the same order; measured: a few 1e-16 V), half a sensor quantum for the float C build in
closed loop (measured about 1 nm).
"""

from __future__ import annotations

import copy
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.control.controller import CONTROLLER_VERSION, Controller, CrossTerm, controller_schema, load_controller
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.errors import ModelError, PiezoIdentWarning
from piezo_ident.export import export_controller
from piezo_ident.export.harness import CHarness, find_cc
from piezo_ident.simulate.loop import simulate_closed_loop
from piezo_ident.simulate.plant import paper_cantilever

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _loop_reference import reference_loop, reference_replay  # noqa: E402

TS = 2e-4
CC = find_cc()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler on the PATH")


@pytest.fixture(scope="module")
def mimo():
    from piezo_ident.control.imc import synthesize_controller

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return synthesize_controller(paper_cantilever(TS).to_model(), 0.02).controller


def sequences(controller, n=2500, seed=5):
    """Closed-loop r and m of steps on both axes, both directions, and an output disturbance on z."""
    k = np.arange(n)
    r = {"y": np.where(k < 40, 0.0, np.where(k < 1300, 23.0, 4.0)),
         "z": np.where(k < 500, 0.0, np.where(k < 1900, 11.0, -3.0))}
    dist = {"y": np.zeros(n), "z": np.where(k >= 2100, 1.5, 0.0)}
    res = simulate_closed_loop(controller, paper_cantilever(TS), r, disturbance=dist, rng=np.random.default_rng(seed))
    return res


# --------------------------------------------------------------------------------------------------- format

def test_version_2_written_only_with_cross_terms_and_read_back(mimo, tmp_path):
    from piezo_ident.control.controller import save_controller

    assert CONTROLLER_VERSION == 3 and mimo.version == 2 and mimo.is_mimo
    d = mimo.to_dict()
    assert d["version"] == 2 and set(d["axes"]["y"]["cross"]) == {"z"} and set(d["axes"]["z"]["cross"]) == {"y"}
    for ax in "yz":
        term = d["axes"][ax]["cross"]["z" if ax == "y" else "y"]
        assert term["internal_model"]["b"][0] == 0.0
    path = tmp_path / "c.json"
    save_controller(mimo, path)
    back = load_controller(path)
    assert back.version == 2
    for ax in "yz":
        o = "z" if ax == "y" else "y"
        np.testing.assert_array_equal(back.axes[ax].cross[o].imc_controller.b, mimo.axes[ax].cross[o].imc_controller.b)
        np.testing.assert_array_equal(back.axes[ax].cross[o].internal_model.a, mimo.axes[ax].cross[o].internal_model.a)
    # the same axes without cross terms are a version-1 controller, readable by this reader
    plain = Controller(TS, {ax: type(a)(a.compensator, a.voltage_limits_v, a.imc_controller, a.internal_model)
                            for ax, a in mimo.axes.items()})
    assert plain.to_dict()["version"] == 1 and not plain.is_mimo
    assert Controller.from_dict(plain.to_dict()).version == 1
    # a version-2 file without cross terms is the version-1 loop and is read as such
    v2_plain = plain.to_dict()
    v2_plain["version"] = 2
    assert not Controller.from_dict(v2_plain).is_mimo


def test_schema_covers_both_versions(mimo):
    import jsonschema

    schema = controller_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    d = _doc(mimo)
    validator.validate(d)
    d["version"] = 1
    assert not validator.is_valid(d)          # cross terms need version 2
    d["version"] = 2
    d["axes"]["y"]["cross"]["z"]["internal_model"]["b"][0] = 1e-9
    assert not validator.is_valid(d)          # the cross internal model is strictly causal


def _doc(mimo):
    from piezo_ident.io.files import to_json_types

    return json.loads(json.dumps(to_json_types(mimo.to_dict())))


BAD = [
    (lambda d: d["axes"]["y"].update(cross={"x": d["axes"]["y"]["cross"]["z"]}), "from axis x, which"),
    (lambda d: d["axes"]["y"].update(cross={"y": d["axes"]["y"]["cross"]["z"]}), "its own axis"),
    (lambda d: d["axes"]["z"]["cross"]["y"]["internal_model"]["b"].__setitem__(0, 1e-6), "internal_model/b/0"),
    (lambda d: d["axes"]["y"]["cross"]["z"].update(imc_controller={"b": [1.0], "a": [1.0, -1.02]}),
     "unstable: it has a pole at z = 1.02"),
    (lambda d: d["axes"]["z"]["cross"]["y"].update(internal_model={"b": [0.0, 1.0], "a": [1.0, 0.0, 1.0]}),
     "cross internal_model filter is unstable"),
    (lambda d: d.update(version=1), "says version 1 but axis y has cross terms"),
    (lambda d: d["axes"]["y"]["cross"]["z"].pop("internal_model"), "'internal_model' is a required property"),
]


@pytest.mark.parametrize("mutate, words", BAD)
def test_bad_cross_terms_are_refused_in_one_sentence(mimo, mutate, words):
    d = _doc(mimo)
    mutate(d)
    with pytest.raises(ModelError) as info:
        Controller.from_dict(d, source="c.json")
    assert words in str(info.value) and "\n" not in str(info.value)
    assert str(info.value).startswith("c.json")


@pytest.mark.parametrize("mutate, words", BAD[:4])
def test_cli_refuses_a_bad_version_2_file_and_writes_nothing(mimo, tmp_path, mutate, words):
    d = _doc(mimo)
    mutate(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    out = tmp_path / "c_out"
    runner = CliRunner()
    for args in (["export", str(path), "--format", "c", "-o", str(out)],
                 ["export", str(path), "--format", "matlab", "-o", str(tmp_path / "p.m")],
                 ["validate", str(path), "--model", str(tmp_path / "missing.json")]):
        res = runner.invoke(main, args)
        assert res.exit_code == 2, (args, res.output)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("Error: ") and words in lines[0], res.stderr
        assert "Traceback" not in res.output
    assert not out.exists() and not (tmp_path / "p.m").exists()


def test_cross_term_checks_in_the_constructor():
    with pytest.raises(ModelError, match="strictly causal"):
        CrossTerm(DiscreteTF([0.1], [1.0]), DiscreteTF([0.1, 0.2], [1.0, -0.5]))
    with pytest.raises(ModelError, match="unstable"):
        CrossTerm(DiscreteTF([0.1], [1.0, -1.0]), DiscreteTF([0.0, 0.2], [1.0, -0.5]))


# --------------------------------------------------------------------------------------------------- the loop

def test_replay_is_the_contracts_version_2_lines(mimo):
    res = sequences(mimo)
    ref = reference_replay(mimo.to_dict(), res.r, res.m)
    rep = mimo.replay(res.r, res.m)
    for ax in "yz":
        for key in ("u", "v", "e", "yhat"):
            np.testing.assert_allclose(rep[key][ax], ref[key][ax], rtol=0, atol=1e-12 * 20.0, err_msg=(ax, key))
    # the order matters: e of both axes before either v (forming e_z after v_y changes nothing here, since v_y
    # enters yhat_z only at k+1, but a cross Q fed by the previous e would)
    assert np.max(np.abs(rep["v"]["y"])) > 0


def test_replay_needs_the_axes_its_cross_terms_name(mimo):
    from piezo_ident.errors import InputError

    with pytest.raises(InputError, match="cross terms from axis z"):
        mimo.replay({"y": np.zeros(5)}, {"y": np.zeros(5)})


def test_compiled_loop_is_the_independent_reference_loop(mimo):
    plant = paper_cantilever(TS)
    n = 1500
    k = np.arange(n)
    r = np.column_stack([np.where(k < 30, 0.0, 23.0), np.where(k < 700, 0.0, 11.0)])
    dist = np.zeros((n, 2))
    dist[1100:, 0] = 0.7
    noise = np.random.default_rng(2).standard_normal((n, 2)) * 0.02
    res = simulate_closed_loop(mimo, plant, r, disturbance=dist, noise_um=noise)
    ref = reference_loop(plant, mimo, r, dist, noise, plant.quantum_um)
    for i, ax in enumerate("yz"):
        np.testing.assert_allclose(res.y_true[ax], ref["y_true"][:, i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.u[ax], ref["u"][:, i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.yhat[ax], ref["yhat"][:, i], rtol=0, atol=1e-9)


def test_version_1_loop_is_unchanged_by_zero_cross_filters(mimo):
    """A version-1 axis gets zero cross filters in the kernel: its loop is the version-1 loop to the bit."""
    plain = Controller(TS, {ax: type(a)(a.compensator, a.voltage_limits_v, a.imc_controller, a.internal_model)
                            for ax, a in mimo.axes.items()})
    res = sequences(plain, n=800)
    rep = plain.replay(res.r, res.m)
    for ax in "yz":
        np.testing.assert_array_equal(res.v[ax], rep["v"][ax])


# --------------------------------------------------------------------------------------------------- exports

@needs_cc
def test_c_double_is_the_reference_replay(mimo, tmp_path):
    res = sequences(mimo)
    export_controller(mimo, "c", tmp_path / "c")
    harness = CHarness.build(tmp_path / "c", cc=CC, extra_flags=("-Wshadow",))
    u = harness.replay(res.r, res.m)
    ref = reference_replay(mimo.to_dict(), res.r, res.m)
    for ax in "yz":
        span = np.ptp(mimo.axes[ax].voltage_limits_v)
        np.testing.assert_allclose(u[ax], ref["u"][ax], rtol=0, atol=1e-12 * span, err_msg=ax)


@needs_cc
def test_c_float_runs_the_cross_controller_in_sections(mimo, tmp_path):
    from piezo_ident.export.c import filter_sections as cross_sections

    result = export_controller(mimo, "c", tmp_path / "f", float_type="float")
    source = result.files[1].read_text()
    assert "y_from_z_sos_q" in source and "y_from_z_b_q" not in source and "y_b_q" in source
    CHarness.build(tmp_path / "f", cc=CC, extra_flags=("-Wdouble-promotion", "-Wconversion", "-Wshadow"))
    # the sections are the same transfer function as the file's b, a
    q = mimo.axes["y"].cross["z"].imc_controller
    sos = cross_sections(q.b, q.a)
    w = np.geomspace(1.0, np.pi / TS, 200)
    h = np.ones(w.size, dtype=complex)
    for row in sos:
        h *= DiscreteTF(row[:3], [1.0, row[3], row[4]]).freqresp(w, TS)
    np.testing.assert_allclose(h, q.freqresp(w, TS), rtol=1e-9)


def test_matlab_export_has_the_cross_terms(mimo, tmp_path):
    result = export_controller(mimo, "matlab", tmp_path / "piezo_controller.m")
    text = result.files[0].read_text()
    for a, o in (("y", "z"), ("z", "y")):
        term = mimo.axes[a].cross[o]
        assert f"piezo_{a}.cross.{o}.imc_controller.b = [{repr(float(term.imc_controller.b[0]))}" in text
        assert f"piezo_{a}.cross.{o}.internal_model.a = [1.0" in text
        assert f"Q_{a}_from_{o} = tf(" in text and f"Ghat_{a}_from_{o} = tf(" in text
    assert "every axis's e_k (line 3) is formed before any v_k" in text
    # a version-1 controller's script has no cross terms
    plain = Controller(TS, {ax: type(a)(a.compensator, a.voltage_limits_v, a.imc_controller, a.internal_model)
                            for ax, a in mimo.axes.items()})
    text1 = export_controller(plain, "matlab", tmp_path / "plain.m").files[0].read_text()
    assert ".cross." not in text1 and "Version 2" not in text1


def test_json_export_round_trips_version_2(mimo, tmp_path):
    result = export_controller(mimo, "json", tmp_path / "c.json")
    again = load_controller(result.files[0])
    assert again.version == 2 and copy.deepcopy(again.to_dict())["axes"]["y"]["cross"]["z"] == \
        _doc(mimo)["axes"]["y"]["cross"]["z"]
