"""CONTROLLER.json: schema, round trip, refusals, and the reference replay of the six lines."""

import json

import numpy as np
import pytest

from piezo_ident.control.controller import (AxisController, Controller, controller_schema, load_controller,
                                            save_controller)
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.errors import InputError, ModelError
from piezo_ident.models.hysteresis import PIModel


def tiny_controller() -> Controller:
    comp = PIModel(radii=[0.0, 1.0], weights=[0.5, 0.25], offset=0.1, initial_state=[0.0, 0.0])
    ax = AxisController(compensator=comp, voltage_limits_v=(-10.0, 10.0),
                        imc_controller=DiscreteTF([0.5, 0.1], [1.0, -0.5]),
                        internal_model=DiscreteTF([0.0, 0.4], [1.0, -0.6]),
                        extra={"design": "hand"})
    return Controller(sample_time_s=1e-3, axes={"y": ax, "z": ax}, extra={"note": "tiny"})


def contract_example() -> dict:
    """The example document of contract section 3, literally."""
    ax = {"compensator": {"radii": [0.0, 0.41], "weights": [0.52, -0.03], "offset": 0.0,
                          "initial_state": [0.0, 0.0]},
          "voltage_limits": [-10.0, 10.0],
          "imc_controller": {"b": [0.03, 0.01], "a": [1.0, -0.96]},
          "internal_model": {"b": [0.0, 0.02, 0.01], "a": [1.0, -1.6, 0.63]}}
    return {"schema": "piezo-ident/controller", "version": 1, "sample_time": 0.0002,
            "axes": {"y": ax, "z": json.loads(json.dumps(ax))}}


def test_contract_example_is_valid_and_round_trips():
    c = Controller.from_dict(contract_example())
    assert c.sample_time_s == 2e-4
    d = c.to_dict()
    for key in ("schema", "version", "sample_time", "axes", "producer"):
        assert key in d
    ex = contract_example()
    for axis in ("y", "z"):
        for key in ("compensator", "voltage_limits", "imc_controller", "internal_model"):
            assert d["axes"][axis][key] == ex["axes"][axis][key]


def test_save_load_round_trip_keeps_extra_keys(tmp_path):
    c = tiny_controller()
    path = tmp_path / "controller.json"
    save_controller(c, path)
    text = path.read_text()
    assert "NaN" not in text
    c2 = load_controller(path)
    assert c2.to_dict() == c.to_dict()
    assert c2.extra == {"note": "tiny"}
    assert c2.axes["y"].extra == {"design": "hand"}
    np.testing.assert_array_equal(c2.axes["z"].compensator.weights, [0.5, 0.25])


def test_schema_is_draft_2020_12_and_checks_the_example():
    import jsonschema

    schema = controller_schema()
    assert schema["$schema"].endswith("2020-12/schema")
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.Draft202012Validator(schema).validate(contract_example())


@pytest.mark.parametrize("mutate, words", [
    (lambda d: d.update(version=4), "version 4"),
    (lambda d: d.update(schema="piezo-ident/model"), "not a piezo-ident controller"),
    (lambda d: d["axes"]["y"].pop("internal_model"), "internal_model"),
    (lambda d: d["axes"]["z"]["imc_controller"].pop("a"), "'a' is a required property"),
    (lambda d: d["axes"]["y"]["internal_model"]["b"].__setitem__(0, 1e-6), "internal_model/b/0"),
    (lambda d: d["axes"]["y"]["imc_controller"]["a"].__setitem__(0, 2.0), "imc_controller/a/0"),
    (lambda d: d["axes"]["y"].update(voltage_limits=[10.0, -10.0]), "low < high"),
    (lambda d: d["axes"]["y"].update(voltage_limits=[-10.0]), "voltage_limits"),
    (lambda d: d.update(sample_time=-1.0), "sample_time"),
    (lambda d: d["axes"]["y"]["compensator"].update(weights=[1.0]), "weights"),
    (lambda d: d["axes"]["y"]["compensator"].update(radii=["a", 1]), "radii"),
    (lambda d: d.update(axes={}), "axes"),
])
def test_bad_documents_are_refused_with_one_sentence(mutate, words):
    d = contract_example()
    mutate(d)
    with pytest.raises(ModelError) as info:
        Controller.from_dict(d, source="c.json")
    msg = str(info.value)
    assert words in msg
    assert "\n" not in msg


def test_load_controller_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_controller(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        load_controller(bad)
    v2 = tmp_path / "v2.json"
    d = contract_example()
    d["version"] = 7
    v2.write_text(json.dumps(d))
    with pytest.raises(ModelError, match="version 7"):
        load_controller(v2)


def test_constructor_refuses_a_non_causal_internal_model():
    comp = PIModel(radii=[0.0], weights=[1.0])
    with pytest.raises(ModelError, match="strictly causal"):
        AxisController(comp, (-1.0, 1.0), DiscreteTF([1.0], [1.0]), DiscreteTF([0.1, 0.2], [1.0, -0.5]))
    with pytest.raises(ModelError, match="a\\[0\\] = 1"):
        DiscreteTF([1.0], [2.0, 1.0])
    tf = DiscreteTF.normalised([2.0, 1.0], [2.0, -1.0])
    np.testing.assert_array_equal(tf.a, [1.0, -0.5])
    np.testing.assert_array_equal(tf.b, [1.0, 0.5])


def test_replay_matches_a_hand_computation():
    c = tiny_controller()
    r = np.array([1.0, 1.0, 1.0, 0.0])
    m = np.array([0.0, 0.2, 0.5, 0.4])
    out = c.replay({"y": r}, {"y": m})
    # Q: v_k = 0.5 v_{k-1} + 0.5 e_k + 0.1 e_{k-1};  G: yhat_k = 0.6 yhat_{k-1} + 0.4 v_{k-1}
    # k=0: yhat=0, e=1, v=0.5
    # k=1: yhat=0.4*0.5=0.2, e=1-(0.2-0.2)=1, v=0.25+0.5+0.1=0.85
    # k=2: yhat=0.12+0.34=0.46, e=1-(0.5-0.46)=0.96, v=0.425+0.48+0.1=1.005
    # k=3: yhat=0.276+0.402=0.678, e=0-(0.4-0.678)=0.278, v=0.5025+0.139+0.096=0.7375
    np.testing.assert_allclose(out["yhat"]["y"], [0.0, 0.2, 0.46, 0.678], atol=1e-14)
    np.testing.assert_allclose(out["e"]["y"], [1.0, 1.0, 0.96, 0.278], atol=1e-14)
    np.testing.assert_allclose(out["v"]["y"], [0.5, 0.85, 1.005, 0.7375], atol=1e-14)
    # compensator: p0 = v; p1 = play radius 1 from 0: 0, 0, 0.005, 0.005
    # U = 0.1 + 0.5 p0 + 0.25 p1
    np.testing.assert_allclose(out["u"]["y"], [0.35, 0.525, 0.1 + 0.5025 + 0.00125, 0.1 + 0.36875 + 0.00125],
                               atol=1e-14)


def test_replay_clips_to_the_voltage_limits_and_checks_axes():
    c = tiny_controller()
    out = c.replay({"z": np.full(50, 100.0)}, {"z": np.zeros(50)})
    assert out["u"]["z"].max() == 10.0
    assert set(out["v"]) == {"z"}
    with pytest.raises(InputError, match="no axis"):
        c.replay({"x": np.zeros(3)}, {"x": np.zeros(3)})
    with pytest.raises(InputError, match="samples"):
        c.replay({"y": np.zeros(3)}, {"y": np.zeros(4)})
    with pytest.raises(InputError, match="axes"):
        c.replay({"y": np.zeros(3)}, {"z": np.zeros(3)})


def test_save_on_a_read_only_or_full_disk_is_one_input_error(tmp_path, monkeypatch):
    import errno
    import os

    c = Controller.from_dict(contract_example())
    target = tmp_path / "c.json"
    save_controller(c, target)
    before = target.read_bytes()

    def refuse(src, dst):
        raise OSError(errno.EROFS, "Read-only file system", str(dst))

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(InputError, match="cannot write .*Read-only file system"):
        save_controller(c, target)
    assert target.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["c.json"]


def test_poles_are_computed_once_and_handed_out_as_copies(monkeypatch):
    calls = []
    roots = np.roots
    monkeypatch.setattr(np, "roots", lambda c: calls.append(1) or roots(c))
    tf = DiscreteTF([0.2, 0.1], [1.0, -1.1, 0.3])
    p = tf.poles()
    tf.poles()
    assert len(calls) == 1
    with pytest.raises(ValueError):              # the coefficients cannot change under the cached poles
        tf.a[1] = -2.0
    np.testing.assert_allclose(np.sort(p.real), [0.5, 0.6], rtol=1e-12)
    p[:] = 7.0                                   # the caller's copy: the filter's poles stay as they were
    np.testing.assert_allclose(np.sort(tf.poles().real), [0.5, 0.6], rtol=1e-12)
    assert tf.is_stable()
    assert not DiscreteTF([1.0], [1.0, -1.0]).is_stable()
