"""A controller whose filters are unstable is refused on read: by the library, by validate and by export (issue #11)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.cli.main import main
from piezo_ident.control.controller import AxisController, Controller, load_controller
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.errors import ModelError
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import paper_cantilever
from test_controller import contract_example

TS = 2e-4


def good_document() -> dict:
    """The example document of contract section 3: a first-order Q and a stable, strictly causal Ĝ on both axes."""
    return contract_example()


# (axis, filter, denominator, what the sentence must say)
UNSTABLE = [
    ("y", "imc_controller", [1.0, -1.5], "z = 1.5"),                       # the pole of issue #11
    ("z", "internal_model", [1.0, -2.0, 1.1], "modulus 1.049"),            # a complex pair at 1 ± 0.316j
    ("y", "internal_model", [1.0, -1.0], "z = 1 "),                        # an integrator: on the circle
]


def unstable_document(axis: str, key: str, a: list) -> dict:
    doc = good_document()
    doc["axes"][axis][key]["a"] = a
    return doc


@settings(max_examples=200, deadline=None)
@given(real=st.lists(st.floats(-3.0, 3.0), max_size=4),
       pairs=st.lists(st.tuples(st.floats(0.0, 3.0), st.floats(0.05, 3.1)), max_size=2))
def test_is_stable_is_every_pole_strictly_inside_the_unit_circle(real, pairs):
    poles = list(real) + [r * np.exp(s * 1j * phi) for r, phi in pairs for s in (1, -1)]
    moduli = np.abs(poles)
    if np.any(np.abs(moduli - 1.0) < 1e-3):       # exactly on the circle is the next test's business
        return
    tf = DiscreteTF([1.0], np.real(np.poly(poles)) if poles else [1.0])
    assert tf.is_stable() == bool(np.all(moduli < 1.0))


def test_poles_on_the_circle_are_not_stable():
    assert not DiscreteTF([1.0], [1.0, -1.0]).is_stable()
    assert not DiscreteTF([1.0], [1.0, 0.0, 1.0]).is_stable()            # ± j
    assert DiscreteTF([1.0, 2.0, 3.0], [1.0]).is_stable()                # FIR: no poles
    assert DiscreteTF([1.0], [1.0, -0.5, 0.0]).is_stable()               # a trailing zero is no pole


@pytest.mark.parametrize("axis,key,a,needle", UNSTABLE)
def test_reading_refuses_it_naming_the_file_axis_and_filter(axis, key, a, needle):
    with pytest.raises(ModelError) as exc:
        Controller.from_dict(unstable_document(axis, key, a), source="ctrl.json")
    msg = str(exc.value)
    assert msg.startswith(f"ctrl.json, axis {axis}: the {key} filter is unstable")
    assert needle in msg and "unit circle" in msg


def test_building_one_in_python_is_refused_too():
    comp = PIModel(radii=[0.0], weights=[1.0], input_unit="um", output_unit="V")
    with pytest.raises(ModelError, match="imc_controller filter is unstable"):
        AxisController(comp, (-10.0, 10.0), DiscreteTF([0.5], [1.0, -1.5]), DiscreteTF([0.0, 0.4], [1.0, -0.6]))


def test_a_stable_document_still_loads(tmp_path):
    path = tmp_path / "ok.json"
    path.write_text(json.dumps(good_document()))
    assert set(load_controller(path).axes) == {"y", "z"}


# ----------------------------------------------------------------------------- the commands
@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.json"
    path.write_text(json.dumps(paper_cantilever(TS).to_model()))
    return path


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _one_sentence(res, path, axis, key, needle):
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    err = res.stderr.strip()
    assert "\n" not in err and err.startswith("Error: ")
    assert str(path) in err and f"axis {axis}" in err and f"the {key} filter is unstable" in err and needle in err
    assert res.stdout == ""


@pytest.mark.parametrize("axis,key,a,needle", UNSTABLE)
def test_validate_refuses_it_and_writes_no_report(tmp_path, model_path, axis, key, a, needle):
    path = tmp_path / "unstable.json"
    path.write_text(json.dumps(unstable_document(axis, key, a)))
    report = tmp_path / "report"
    res = _run("validate", path, "--model", model_path, "--report", report)
    _one_sentence(res, path, axis, key, needle)
    assert not report.exists()


@pytest.mark.parametrize("fmt,out", [("c", "c_out"), ("matlab", "ctrl.m"), ("json", "ctrl_norm.json")])
@pytest.mark.parametrize("axis,key,a,needle", UNSTABLE)
def test_export_refuses_it_and_writes_nothing(tmp_path, fmt, out, axis, key, a, needle):
    path = tmp_path / "unstable.json"
    path.write_text(json.dumps(unstable_document(axis, key, a)))
    before = sorted(p.name for p in tmp_path.iterdir())
    res = _run("export", path, "--format", fmt, "-o", tmp_path / out)
    _one_sentence(res, path, axis, key, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_the_same_commands_accept_the_stable_document(tmp_path):
    path = tmp_path / "ok.json"
    path.write_text(json.dumps(good_document()))
    res = _run("export", path, "--format", "json", "-o", tmp_path / "norm.json")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "norm.json").exists()
