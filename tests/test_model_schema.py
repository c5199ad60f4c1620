"""The JSON Schema of MODEL.json (piezo_ident/data/model.schema.json), checked on every read and write.

- It is a valid draft 2020-12 schema, and every MODEL.json the project writes matches it (the truth file of the
  embedded dataset, the committed demo model, fresh fit-dynamics / fit-hysteresis output for direct and coupling
  paths, a simulated plant's document), checked with jsonschema directly, not through our helper.
- A document breaking contract section 4 is refused on reading with one sentence naming the file and the place
  in the document; keys the contract does not name are allowed anywhere.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from piezo_ident.errors import ModelError
from piezo_ident.io.modelfile import check_model, load_model, update_model
from piezo_ident.io.schema import load_schema

ROOT = Path(__file__).resolve().parents[1]
TRUTH = ROOT / "datasets" / "paper-cantilever" / "truth.json"
DEMO_MODEL = ROOT / "reports" / "paper-cantilever" / "model.json"


def validator():
    return jsonschema.Draft202012Validator(load_schema("model.schema.json"))


def test_the_schema_is_draft_2020_12():
    schema = load_schema("model.schema.json")
    assert schema["$schema"].endswith("2020-12/schema")
    jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("path", [TRUTH, DEMO_MODEL], ids=["truth.json", "demo model.json"])
def test_committed_models_match(path):
    validator().validate(json.loads(path.read_text()))


def test_a_simulated_plant_document_matches():
    from piezo_ident.simulate.plant import paper_cantilever

    doc = paper_cantilever().to_model()
    validator().validate(json.loads(json.dumps(doc)))


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """MODEL.json written by fit-dynamics and fit-hysteresis: both direct paths of y, the coupling y -> z."""
    from piezo_ident.cli.main import main

    d = tmp_path_factory.mktemp("schema")
    model = d / "model.json"
    t = np.arange(4000) * 2e-4
    u = 8.0 * np.sin(2 * np.pi * 2.0 * t)
    sine = d / "sine.csv"
    pd.DataFrame({"t": t, "u_y": u, "u_z": 0.0 * u, "y": 3.0 * u + 0.5 * np.sin(2 * np.pi * 2.0 * t - 0.4),
                  "z": 0.1 * u}).to_csv(sine, index=False)
    step = ROOT / "datasets" / "paper-cantilever" / "step_y_10V.csv.gz"
    for args in (["fit-dynamics", step, "--axis", "y"],
                 ["fit-dynamics", step, "--axis", "z", "--from-axis", "y"],
                 ["fit-hysteresis", sine, "--axis", "y", "--operators", "4", "--voltage-limits", "-10", "10"],
                 ["fit-hysteresis", sine, "--axis", "z", "--from-axis", "y", "--operators", "2"]):
        res = CliRunner().invoke(main, [str(a) for a in args] + ["-o", str(model)])
        assert res.exit_code == 0, res.output
    return model


def test_fit_output_matches(fitted):
    doc = json.loads(fitted.read_text())
    validator().validate(doc)
    assert {"hysteresis", "dynamics", "voltage_limits"} <= set(doc["axes"]["y"])
    assert {"hysteresis", "dynamics"} <= set(doc["axes"]["z"]["coupling"]["y"])


def _set(*path, value):
    def edit(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return edit


def _drop(*path):
    def edit(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
    return edit


BAD = {
    "negative radius": (_set("axes", "y", "hysteresis", "radii", 1, value=-0.8),
                        "axes/y/hysteresis/radii/1: it must be non-negative, not -0.8"),
    "text weight": (_set("axes", "y", "hysteresis", "weights", 0, value="2.2"),
                    'axes/y/hysteresis/weights/0: "2.2" is not a number'),
    "no offset": (_drop("axes", "z", "hysteresis", "offset"), "axes/z/hysteresis: 'offset' is a required property"),
    "no radii": (_drop("axes", "y", "hysteresis", "radii"), "axes/y/hysteresis: 'radii' is a required property"),
    "fractional delay": (_set("axes", "y", "hysteresis", "delay_samples", value=1.5),
                         "axes/y/hysteresis/delay_samples: 1.5 is not a whole number"),
    "negative delay": (_set("axes", "y", "hysteresis", "delay_samples", value=-2),
                       "axes/y/hysteresis/delay_samples: it must be non-negative, not -2"),
    "initial state not a list": (_set("axes", "y", "hysteresis", "initial_state", value=0.0),
                                 "axes/y/hysteresis/initial_state: 0.0 is not an array"),
    "flat zeros": (_set("axes", "y", "dynamics", "zeros", value=[-7461.0, 0.0]),
                   "is not an array (a zero or pole as [re, im] in rad/s)"),
    "pole of three numbers": (_set("axes", "z", "dynamics", "poles", 0, value=[-2000.0, 0.0, 1.0]),
                              "axes/z/dynamics/poles/0: it has 3 entries where at most 2 are needed"),
    "no poles": (_drop("axes", "y", "dynamics", "poles"), "axes/y/dynamics: 'poles' is a required property"),
    "text gain": (_set("axes", "y", "dynamics", "gain", value="big"),
                  'axes/y/dynamics/gain: "big" is not a number or null'),
    "negative input delay": (_set("axes", "y", "dynamics", "delay_s", value=-1e-4),
                             "axes/y/dynamics/delay_s: it must be non-negative, not -0.0001"),
    "text static gain": (_set("axes", "y", "dynamics", "static_gain", value="3"),
                         'axes/y/dynamics/static_gain: "3" is not a number'),
    "zero sample time": (_set("axes", "y", "sensor", "sample_time", value=0.0),
                         "axes/y/sensor/sample_time: it must be positive, not 0.0"),
    "negative noise": (_set("axes", "z", "sensor", "noise_std_um", value=-0.02),
                       "axes/z/sensor/noise_std_um: it must be non-negative, not -0.02"),
    "coupling not an object": (_set("axes", "y", "coupling", value=[]), "axes/y/coupling: [] is not a JSON object"),
    "coupling path not an object": (_set("axes", "y", "coupling", "z", value=3),
                                    "axes/y/coupling/z: 3 is not a JSON object"),
    "bad coupling hysteresis": (_set("axes", "y", "coupling", "z", "hysteresis", "weights", value=None),
                                "axes/y/coupling/z/hysteresis/weights: null is not an array"),
    "one voltage limit": (_set("axes", "y", "voltage_limits", value=[-10.0]),
                          "axes/y/voltage_limits: it has 1 entry where at least 2 are needed ([low, high]"),
    "axis not an object": (_set("axes", "z", value=[1, 2]), "axes/z: [1, 2] is not a JSON object"),
    "axes not an object": (_set("axes", value=[]), "at axes: [] is not a JSON object"),
    "producer not text": (_set("producer", value=1), "at producer: 1 is not a string"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_documents_are_refused_with_one_sentence(tmp_path, case):
    edit, words = BAD[case]
    doc = json.loads(TRUTH.read_text())
    edit(doc)
    path = tmp_path / "M.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ModelError) as info:
        load_model(path)
    msg = str(info.value)
    assert msg.startswith(f"{path} does not match the model schema at "), msg
    assert words in msg, msg
    assert "\n" not in msg and len(msg) < 300 + len(str(path))
    with pytest.raises(jsonschema.ValidationError):   # the schema itself refuses it, not only our reader
        validator().validate(doc)


def test_keys_the_contract_does_not_name_are_allowed():
    doc = json.loads(TRUTH.read_text())
    doc["notes"] = {"operator": "A. N. Other"}
    doc["axes"]["y"]["comment"] = "capacitive sensor, 20 µm range"
    doc["axes"]["y"]["hysteresis"]["fit"] = {"rms_error_um": 0.01}
    doc["axes"]["y"]["dynamics"]["uncertainty"] = [1, 2]
    doc["axes"]["x"] = {}                                # an axis the tools do not use
    doc["axes"]["y"]["coupling"]["z"]["provenance"] = "made up"
    assert check_model(copy.deepcopy(doc), "M.json") == doc
    validator().validate(doc)


def test_a_model_of_a_frequency_response_alone_matches():
    # contract section 4: no hysteresis section, static_gain K beside D(s), with an input delay
    doc = {"schema": "piezo-ident/model", "version": 1,
           "axes": {"y": {"dynamics": {"gain": None, "zeros": [], "poles": [[-300.0, 2000.0], [-300.0, -2000.0]],
                                       "static_gain": 2.5, "delay_s": 4e-4}}}}
    validator().validate(doc)
    check_model(doc, "frf.json")


def test_update_model_never_writes_a_file_it_would_refuse(tmp_path):
    path = tmp_path / "model.json"
    update_model(path, "y", "sensor", {"noise_std_um": 0.02, "quantum_um": 0.0})
    before = path.read_bytes()
    with pytest.raises(ModelError, match=r"model\.json does not match the model schema at axes/y/hysteresis/radii/0"):
        update_model(path, "y", "hysteresis", {"radii": [-1.0], "weights": [1.0], "offset": 0.0})
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["model.json"]
    # numpy values are what the fitters hand over: checked as the JSON they become
    update_model(path, "y", "hysteresis", {"radii": np.array([0.0, 1.0]), "weights": np.array([1.0, 0.1]),
                                           "offset": np.float64(0.0), "delay_samples": np.int64(2)})
    assert load_model(path)["axes"]["y"]["hysteresis"]["delay_samples"] == 2


def test_the_controller_reader_uses_the_same_check():
    from piezo_ident.control.controller import Controller
    from piezo_ident.io.schema import check_document

    doc = json.loads((ROOT / "reports" / "paper-cantilever" / "controller.json").read_text())
    doc["axes"]["y"]["compensator"]["radii"][0] = -1.0
    with pytest.raises(ModelError) as direct:
        check_document(doc, "controller.schema.json", "c.json", "controller")
    with pytest.raises(ModelError) as read:
        Controller.from_dict(doc, source="c.json")
    assert str(read.value) == str(direct.value)
    assert "c.json does not match the controller schema at axes/y/compensator/radii/0: it must be non-negative" \
        in str(read.value)
