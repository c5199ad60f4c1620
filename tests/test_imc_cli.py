"""`piezo-ident synth-imc` through click's CliRunner: exit codes 0/1/2, the file, the summary."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main
from piezo_ident.control.controller import load_controller
from piezo_ident.simulate.plant import paper_cantilever


@pytest.fixture
def model_path(tmp_path):
    model = paper_cantilever().to_model()
    for ax in ("y", "z"):
        model["axes"][ax]["dynamics"]["sample_time"] = 2e-4
    path = tmp_path / "model.json"
    path.write_text(json.dumps(model))
    return path


def run(*args):
    return CliRunner().invoke(main, ["synth-imc", *map(str, args)])


def test_full_design_writes_the_controller_and_exits_0(model_path, tmp_path):
    out = tmp_path / "controller.json"
    res = run(model_path, "--settling-time", 0.02, "-o", out)
    assert res.exit_code == 0, res.output + res.stderr
    text = res.stdout
    for words in ("axis y: full design", "axis z: full design", "tau = ", "filter order 1", "undershoot",
                  "robustness", f"wrote {out}"):
        assert words in text
    c = load_controller(out)
    assert c.sample_time_s == 2e-4 and set(c.axes) == {"y", "z"}
    assert c.extra["design"]["meets_spec"] is True
    assert "Traceback" not in res.output


def test_static_design_writes_the_file_says_so_and_exits_1(model_path, tmp_path):
    out = tmp_path / "controller.json"
    res = run(model_path, "--settling-time", 0.02, "-o", out, "--design", "static")
    assert res.exit_code == 1
    assert out.exists()
    assert "MISSES THE SPEC" in res.stdout and "poles of D" in res.stdout
    assert "warning:" in res.stderr
    assert load_controller(out).extra["design"]["method"] == "static"


def test_json_summary(model_path, tmp_path):
    out = tmp_path / "c.json"
    res = run(model_path, "--settling-time", 0.05, "-o", out, "--json", "--settling-band", 0.02)
    assert res.exit_code == 0, res.stderr
    s = json.loads(res.stdout)
    assert s["meets_spec"] is True and s["output"] == str(out) and s["settling_band"] == 0.02
    for ax in ("y", "z"):
        a = s["axes"][ax]
        assert abs(a["settling_time_s"] - 0.05) <= 2e-4
        assert a["filter_order"] == 1 and a["min_tolerated_error"] >= 1.0 - 1e-9


def test_other_sample_time_warns_and_is_used(model_path, tmp_path):
    out = tmp_path / "c.json"
    res = run(model_path, "--settling-time", 0.02, "-o", out, "--sample-time", 1e-4)
    assert res.exit_code == 0, res.stderr
    assert "resampled" in res.stderr
    assert load_controller(out).sample_time_s == 1e-4


@pytest.mark.parametrize("args, words", [
    (("--settling-time", 0.001), "sample periods"),
    (("--settling-time", 0.02, "--settling-band", 2.0), "band"),
    (("--settling-time", 0.02, "--sample-time", -1.0), "positive"),
])
def test_bad_input_exits_2_without_a_file(model_path, tmp_path, args, words):
    out = tmp_path / "c.json"
    res = run(model_path, "-o", out, *args)
    assert res.exit_code == 2
    assert res.stderr.startswith("Error: ") and words in res.stderr
    assert "Traceback" not in res.output
    assert not out.exists()


def test_bad_model_files_exit_2(tmp_path, model_path):
    out = tmp_path / "c.json"
    res = run(tmp_path / "missing.json", "--settling-time", 0.02, "-o", out)
    assert res.exit_code == 2 and "does not exist" in res.stderr
    incomplete = tmp_path / "incomplete.json"
    model = json.loads(model_path.read_text())
    del model["axes"]["z"]["dynamics"]
    incomplete.write_text(json.dumps(model))
    res = run(incomplete, "--settling-time", 0.02, "-o", out)
    assert res.exit_code == 2 and "no dynamics for axis z" in res.stderr
    assert not out.exists()
    res = run(model_path, "--settling-time", 0.02, "-o", tmp_path / "nodir" / "c.json")
    assert res.exit_code == 2 and "does not exist" in res.stderr


def test_failed_run_leaves_an_existing_controller_untouched(model_path, tmp_path):
    out = tmp_path / "c.json"
    out.write_text("old")
    res = run(model_path, "--settling-time", 0.0001, "-o", out)
    assert res.exit_code == 2
    assert out.read_text() == "old"


def test_missing_required_option_is_a_usage_error(model_path, tmp_path):
    res = run(model_path, "-o", tmp_path / "c.json")
    assert res.exit_code == 2 and "--settling-time" in res.stderr
