"""export: the normalised JSON, the MATLAB script, atomic writes, and the CLI (bad input -> one sentence, exit 2)."""

from __future__ import annotations

import hashlib
import json
import os
import re

import numpy as np
import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.control.controller import AxisController, Controller, load_controller, save_controller
from piezo_ident.control.discrete import DiscreteTF
from piezo_ident.errors import InputError, ModelError, PiezoIdentWarning
from piezo_ident.export import export_controller, normalised_json
from piezo_ident.export.matlab import render_matlab
from piezo_ident.models.hysteresis import PIModel
from piezo_ident.simulate.plant import paper_cantilever

TS = 2e-4


def small_controller(continuous: bool = False) -> Controller:
    """Inverse of the paper's hysteresis, a first-order Q, ZOH Ĝ; optionally with continuous-time forms."""
    pc = paper_cantilever(TS)
    lam = float(np.exp(-TS / 0.006))
    axes = {}
    for ax in "yz":
        path = pc.paths[(ax, ax)]
        hy = PIModel(path.hysteresis.radii, path.hysteresis.weights, offset=0.1,
                     initial_state=np.full(path.hysteresis.radii.size, 0.05))
        bg, ag = path.dynamics.sensor_tf(TS)
        extra = {}
        if continuous:
            extra = {"continuous_time": {"D": {"num": path.dynamics.num.tolist(), "den": path.dynamics.den.tolist()},
                                         "F": {"num": [1.0], "den": [0.006, 1.0]}, "K": 1.0, "note": "reference"}}
        axes[ax] = AxisController(hy.inverse(), (-10.0, 10.0), DiscreteTF([1.0 - lam], [1.0, -lam]),
                                  DiscreteTF(bg, ag), extra=extra)
    return Controller(TS, axes, extra={"design": {"settling_time": 0.018}})


@pytest.fixture
def controller_file(tmp_path):
    path = tmp_path / "controller.json"
    save_controller(small_controller(continuous=True), path)
    return path


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def listing(directory) -> list[str]:
    return sorted(str(p.relative_to(directory)) for p in directory.rglob("*"))


# --------------------------------------------------------------------------- json

def test_json_is_normalised_stable_and_schema_checked(tmp_path, controller_file):
    out = tmp_path / "norm.json"
    res = export_controller(load_controller(controller_file), "json", out)
    text = out.read_text()
    assert res.files == [out] and text == normalised_json(json.loads(text))
    doc = json.loads(text)
    assert list(doc) == sorted(doc) and list(doc["axes"]["y"]) == sorted(doc["axes"]["y"])
    # the same controller, bit for bit
    again = load_controller(out)
    assert again.to_dict() == load_controller(controller_file).to_dict()
    # re-exporting the normalised file is the identity; a reshuffled, re-indented file gives the same bytes
    shuffled = tmp_path / "shuffled.json"
    raw = json.loads(controller_file.read_text())
    shuffled.write_text(json.dumps(dict(reversed(list(raw.items()))), indent=7))
    for src in (out, shuffled):
        dst = tmp_path / f"from_{src.stem}.json"
        r2 = export_controller(load_controller(src), "json", dst)
        assert dst.read_bytes() == out.read_bytes()
        assert r2.controller_sha256 == res.controller_sha256 == hashlib.sha256(out.read_bytes()).hexdigest()


def test_json_into_existing_directory_uses_default_name(tmp_path, controller_file):
    d = tmp_path / "dir"
    d.mkdir()
    res = export_controller(load_controller(controller_file), "json", d)
    assert res.files == [d / "controller.json"] and listing(d) == ["controller.json"]


def test_a_document_is_schema_checked(tmp_path):
    doc = small_controller().to_dict()
    doc["axes"]["y"]["internal_model"]["b"][0] = 0.5  # not strictly causal
    with pytest.raises(ModelError):
        export_controller(doc, "json", tmp_path / "x.json")
    doc = small_controller().to_dict()
    del doc["axes"]["z"]["voltage_limits"]
    with pytest.raises(ModelError, match="schema"):
        export_controller(doc, "c", tmp_path / "c")
    assert listing(tmp_path) == []


# --------------------------------------------------------------------------- matlab

_ASSIGN = re.compile(r"^([A-Za-z][\w.]*) = (\[[^\]]*\]|[-+0-9.eE]+);$", re.M)


def _statements(text: str) -> list[str]:
    """Statements of the script: comments dropped, '...' continuations joined."""
    body = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("%"))
    return [s.strip() for s in re.sub(r"\.\.\.\n\s*", " ", body).splitlines() if s.strip()]


def test_matlab_numbers_round_trip_and_syntax_is_plausible(tmp_path):
    c = small_controller(continuous=True)
    res = export_controller(c, "matlab", tmp_path / "piezo_ctrl.m")
    text = res.files[0].read_text()
    statements = _statements(text)
    joined = "\n".join(statements)
    values = {name: np.array([float(x) for x in re.split(r"[,\s]+", val.strip("[]")) if x])
              for name, val in _ASSIGN.findall(joined)}
    d = c.to_dict()
    assert values["Ts"][0] == d["sample_time"]
    for ax in "yz":
        a = d["axes"][ax]
        expect = {"compensator.radii": a["compensator"]["radii"], "compensator.weights": a["compensator"]["weights"],
                  "compensator.offset": [a["compensator"]["offset"]],
                  "compensator.initial_state": a["compensator"]["initial_state"],
                  "voltage_limits": a["voltage_limits"],
                  "imc_controller.b": a["imc_controller"]["b"], "imc_controller.a": a["imc_controller"]["a"],
                  "internal_model.b": a["internal_model"]["b"], "internal_model.a": a["internal_model"]["a"],
                  "continuous_time.D.num": a["continuous_time"]["D"]["num"],
                  "continuous_time.F.den": a["continuous_time"]["F"]["den"]}
        for key, want in expect.items():
            assert np.array_equal(values[f"piezo_{ax}.{key}"], np.asarray(want, float)), (ax, key)
        assert f"Q_{ax} = tf(piezo_{ax}.imc_controller.b, piezo_{ax}.imc_controller.a, Ts, 'Variable', 'z^-1');" in joined
        assert f"Ghat_{ax} = tf(piezo_{ax}.internal_model.b, piezo_{ax}.internal_model.a, Ts, 'Variable', 'z^-1');" in joined
        assert f"Ghat_{ax}_c = piezo_{ax}.continuous_time.K * D_{ax}_c;" in joined
        assert f"F_{ax}_c = tf(" in joined
    # plausible syntax: balanced brackets per statement, statements end in ';' or are control words,
    # if/try blocks closed, no Python leftovers
    depth = 0
    for s in statements:
        assert s.count("[") == s.count("]") and s.count("(") == s.count(")"), s
        assert s.count("'") % 2 == 0, s
        word = s.split()[0]
        if word in ("if", "try"):
            depth += 1
        elif word == "end":
            depth -= 1
        else:
            assert s.endswith(";") or word in ("else", "catch", "pkg"), s
        assert depth >= 0
    assert depth == 0
    assert not re.search(r"\b(None|True|False|nan|inf|array)\b", joined)
    assert res.controller_sha256 in text


def test_matlab_without_continuous_forms_and_odd_axis_names():
    doc = small_controller().to_dict()
    text = render_matlab(doc, sha256="0" * 64)
    assert "_c = tf(" not in text and "Q_y = tf(" in text
    doc["axes"] = {"2-x": doc["axes"]["y"]}
    text = render_matlab(doc, sha256="0" * 64)
    assert "piezo_x2_x = struct();" in text and "Q_x2_x = tf(" in text


def test_matlab_warns_about_a_name_matlab_cannot_call(tmp_path):
    with pytest.warns(PiezoIdentWarning, match="run"):
        export_controller(small_controller(), "matlab", tmp_path / "my-controller.m")
    assert (tmp_path / "my-controller.m").exists()


# --------------------------------------------------------------------------- atomic writes

def test_failure_while_writing_leaves_nothing(tmp_path, monkeypatch):
    import piezo_ident.io.files as ex  # the export writes its files through the one writer

    calls = {"n": 0}
    real_open = open

    def failing_open(path, *args, **kwargs):
        if str(path).endswith("piezo_controller.c"):
            raise PermissionError(13, "Permission denied", str(path))
        calls["n"] += 1
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(ex, "open", failing_open, raising=False)
    # a new nested directory: nothing at all may remain
    with pytest.raises(InputError, match="cannot write into .*Permission denied"):
        export_controller(small_controller(), "c", tmp_path / "a" / "b" / "c")
    assert calls["n"] == 1 and listing(tmp_path) == []
    # an existing directory with an old export: the old files stay as they were
    old = tmp_path / "old"
    old.mkdir()
    (old / "piezo_controller.h").write_text("old header")
    with pytest.raises(InputError):
        export_controller(small_controller(), "c", old)
    assert listing(old) == ["piezo_controller.h"] and (old / "piezo_controller.h").read_text() == "old header"


def test_existing_c_directory_is_updated_in_place(tmp_path):
    d = tmp_path / "fw"
    d.mkdir()
    (d / "main.c").write_text("user code")
    (d / "piezo_controller.h").write_text("stale")
    export_controller(small_controller(), "c", d)
    assert listing(d) == ["main.c", "piezo_controller.c", "piezo_controller.h"]
    assert (d / "main.c").read_text() == "user code" and "stale" not in (d / "piezo_controller.h").read_text()
    mode = os.stat(d / "piezo_controller.c").st_mode & 0o777
    assert mode & 0o600 == 0o600


# --------------------------------------------------------------------------- CLI

def test_cli_c_json_summary(tmp_path, controller_file):
    out = tmp_path / "new" / "fw"
    res = run("export", controller_file, "--format", "c", "-o", out, "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["format"] == "c" and summary["float_type"] == "double"
    assert summary["files"] == [str(out / "piezo_controller.h"), str(out / "piezo_controller.c")]
    header = (out / "piezo_controller.h").read_text()
    assert summary["controller_sha256"] in header
    assert hashlib.sha256(controller_file.read_bytes()).hexdigest() in header  # the source file's own hash
    assert "controller.json" in header


def test_cli_float_and_text_summary(tmp_path, controller_file):
    res = run("export", controller_file, "--format", "c", "-o", tmp_path / "f", "--float")
    assert res.exit_code == 0 and "wrote" in res.output and "float" in res.output
    assert "typedef float piezo_controller_real_t;" in (tmp_path / "f" / "piezo_controller.h").read_text()


def test_cli_json_and_matlab(tmp_path, controller_file):
    assert run("export", controller_file, "--format", "json", "-o", tmp_path / "n.json").exit_code == 0
    assert (tmp_path / "n.json").read_text() == normalised_json(load_controller(controller_file).to_dict())
    assert run("export", controller_file, "--format", "matlab", "-o", tmp_path / "ctrl.m").exit_code == 0
    assert "Q_y = tf(" in (tmp_path / "ctrl.m").read_text()


def _one_sentence_exit_2(res):
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    return lines


@pytest.mark.parametrize("args, message", [
    (["--format", "pdf"], "Invalid value for '--format'"),
    (["--format", "json", "--float"], "--float applies to --format c only"),
])
def test_cli_usage_errors(tmp_path, controller_file, args, message):
    res = run("export", controller_file, *args, "-o", tmp_path / "out")
    _one_sentence_exit_2(res)
    assert message in res.stderr
    assert not (tmp_path / "out").exists()


def test_cli_schema_failure_is_one_sentence(tmp_path):
    bad = tmp_path / "bad.json"
    doc = small_controller().to_dict()
    doc["axes"]["y"]["compensator"]["radii"][1] = -1.0
    bad.write_text(json.dumps(doc))
    res = run("export", bad, "--format", "c", "-o", tmp_path / "out")
    lines = _one_sentence_exit_2(res)
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "schema" in lines[0]
    assert not (tmp_path / "out").exists()
    bad.write_text("{not json")
    lines = _one_sentence_exit_2(run("export", bad, "--format", "json", "-o", tmp_path / "o.json"))
    assert len(lines) == 1 and "not valid JSON" in lines[0]
    lines = _one_sentence_exit_2(run("export", tmp_path / "missing.json", "--format", "json", "-o", tmp_path / "o.json"))
    assert len(lines) == 1 and "does not exist" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]


def test_cli_output_that_cannot_be_written(tmp_path, controller_file):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    before = listing(tmp_path)
    for fmt, out in [("c", blocker), ("c", blocker / "sub"), ("json", tmp_path / "nodir" / "c.json"),
                     ("matlab", blocker / "c.m")]:
        res = run("export", controller_file, "--format", fmt, "-o", out)
        lines = _one_sentence_exit_2(res)
        assert len(lines) == 1 and lines[0].startswith("Error: "), lines
        assert listing(tmp_path) == before
    assert blocker.read_text() == "x"


def test_cli_exports_a_one_axis_controller(tmp_path):
    one = tmp_path / "one.json"
    c = small_controller()
    save_controller(Controller(TS, {"x": c.axes["y"]}), one)
    assert run("export", one, "--format", "c", "-o", tmp_path / "fw").exit_code == 0
    assert "#define PIEZO_CONTROLLER_N_AXES 1" in (tmp_path / "fw" / "piezo_controller.h").read_text()
    assert run("export", one, "--format", "matlab", "-o", tmp_path / "one.m").exit_code == 0


def test_matlab_ghat_uses_k_only_when_the_script_defines_it():
    doc = small_controller().to_dict()
    ax = doc["axes"]["y"]
    for k, defined in ((2.0, True), (True, False)):  # a bool is no gain: neither written nor used
        ax["continuous_time"] = {"D": {"num": [1.0], "den": [1e-3, 1.0]}, "K": k}
        text = render_matlab(doc, sha256="0" * 64)
        assert ("piezo_y.continuous_time.K = 2.0;" in text) is defined
        assert ("Ghat_y_c = piezo_y.continuous_time.K * D_y_c;" in text) is defined
        assert defined or "Ghat_y_c = 1 * D_y_c;" in text
