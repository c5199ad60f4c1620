"""Black-box audit of the ``piezo-ident`` CLI against the contract (section 2), as a demanding user hits it.

Every command is driven through ``click.testing.CliRunner`` on ``piezo_ident.cli.main:main`` (a few through the
real console script, for real stderr and exit codes).  Pinned for every command:

- ``--json`` prints exactly one JSON object on stdout;
- exit status 0 / 1 / 2 (success / result misses a stated target / bad input or usage);
- bad input: exactly one ``Error: ...`` line on stderr, no traceback, exit 2, and a pre-existing output file
  neither modified (bytes and mtime) nor joined by a stray temporary file;
- ``fit-*`` replace only their own section of an existing MODEL.json.

The model and controller are built once per module from the embedded dataset (step files as they are, sine
files decimated to every 10th row so the hysteresis fit stays fast).
"""

from __future__ import annotations

import copy
import gzip
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "datasets" / "paper-cantilever"
STEP = {ax: DATA / f"step_{ax}_10V.csv.gz" for ax in "yz"}
SCRIPT = Path(sys.executable).parent / "piezo-ident"


# --------------------------------------------------------------------------------------------------- helpers

def run(args, **kw):
    """Invoke the CLI in-process; stdout and stderr are kept apart (click >= 8.2)."""
    return CliRunner().invoke(main, [str(a) for a in args], **kw)


def one_json(result) -> dict:
    """The single JSON object a ``--json`` run printed on stdout (fails on anything else)."""
    text = result.stdout.strip()
    assert text, f"no stdout; stderr: {result.stderr}"
    assert "\n" not in text, f"--json printed more than one line on stdout:\n{text[:2000]}"
    obj = json.loads(text)
    assert isinstance(obj, dict)
    return obj


def assert_bad_input(result, *, contains: str | None = None) -> str:
    """Exit 2, exactly one 'Error: ...' line on stderr, no traceback anywhere, on stdout nothing, or with --json
    the same sentence as one JSON object ``{"error": ...}``."""
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr, result.exception)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout
    errors = [line for line in result.stderr.splitlines() if line.startswith("Error: ")]
    assert len(errors) == 1, result.stderr
    assert len(errors[0]) > len("Error: ") + 10, errors[0]
    if result.stdout != "":
        assert json.loads(result.stdout) == {"error": errors[0][len("Error: "):]}, result.stdout
    if contains is not None:
        assert contains.lower() in errors[0].lower(), errors[0]
    return errors[0]


class Guard:
    """Snapshot of a file (bytes, mtime) and of its directory listing, to check a failed run left them alone."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.exists = self.path.exists()
        self.bytes = self.path.read_bytes() if self.exists else None
        self.mtime = self.path.stat().st_mtime_ns if self.exists else None
        self.parent = self.path.parent
        self.listing = sorted(p.name for p in self.parent.iterdir()) if self.parent.is_dir() else None

    def check(self):
        assert self.path.exists() == self.exists, f"{self.path} created or removed"
        if self.exists:
            assert self.path.read_bytes() == self.bytes, f"{self.path} modified"
            assert self.path.stat().st_mtime_ns == self.mtime, f"{self.path} rewritten"
        if self.listing is not None:
            assert sorted(p.name for p in self.parent.iterdir()) == self.listing, "stray files left behind"


def bad(args, guard_path=None, contains=None) -> str:
    """Run ``args`` (with --json), expect bad input, and check ``guard_path`` is untouched."""
    g = Guard(guard_path) if guard_path is not None else None
    res = run(list(args) + ["--json"])
    msg = assert_bad_input(res, contains=contains)
    if g is not None:
        g.check()
    return msg


def write_json(path: Path, obj) -> Path:
    path.write_text(json.dumps(obj))
    return path


def decimate(src: Path, dst: Path, every: int = 10) -> Path:
    """Every ``every``-th data row of a CSV(.gz), header kept; written as plain CSV or .csv.gz."""
    with gzip.open(src, "rt") as fh:
        lines = fh.read().splitlines()
    text = "\n".join([lines[0]] + lines[1::every]) + "\n"
    if dst.name.endswith(".gz"):
        with gzip.open(dst, "wt") as fh:
            fh.write(text)
    else:
        dst.write_text(text)
    return dst


# --------------------------------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Model (both axes, both parts) and controller built once, plus small bad-input files."""
    d = tmp_path_factory.mktemp("cli_audit")
    sines = {ax: decimate(DATA / f"sine_{ax}_10V.csv.gz", d / f"sine_{ax}_dec.csv") for ax in "yz"}
    model = d / "model.json"
    summaries = {}
    for ax in "yz":
        res = run(["fit-dynamics", STEP[ax], "--axis", ax, "-o", model, "--json"])
        assert res.exit_code == 0, res.stderr
        summaries[f"dyn_{ax}"] = one_json(res)
    for ax in "yz":
        res = run(["fit-hysteresis", sines[ax], "--axis", ax, "-o", model, "--json"])
        assert res.exit_code == 0, res.stderr
        summaries[f"hys_{ax}"] = one_json(res)
    controller = d / "controller.json"
    res = run(["synth-imc", model, "--settling-time", "0.02", "-o", controller, "--json"])
    assert res.exit_code == 0, res.stderr
    summaries["synth"] = one_json(res)

    (d / "empty.csv").write_text("")
    (d / "adir").mkdir()
    with gzip.open(STEP["y"], "rt") as fh:
        rows = fh.read().splitlines()
    cells = rows[50].split(",")
    cells[3] = "abc"
    (d / "nonnumeric.csv").write_text("\n".join(rows[:50] + [",".join(cells)] + rows[51:]) + "\n")
    for name, value in (("nancell.csv", "nan"), ("emptycell.csv", ""), ("infcell.csv", "inf")):
        cells = rows[60].split(",")
        cells[3] = value
        (d / name).write_text("\n".join(rows[:60] + [",".join(cells)] + rows[61:]) + "\n")
    (d / "notjson.json").write_text("not json {")
    write_json(d / "other_schema.json", {"schema": "someone-else/thing", "version": 1, "axes": {}})
    write_json(d / "version99.json", {"schema": "piezo-ident/model", "version": 99, "axes": {}})
    write_json(d / "list.json", [1, 2, 3])
    return {"dir": d, "model": model, "controller": controller, "sines": sines, "summaries": summaries}


@pytest.fixture
def model_copy(work, tmp_path):
    """A fresh copy of the fitted model, as the pre-existing MODEL.json of a run."""
    p = tmp_path / "MODEL.json"
    shutil.copy(work["model"], p)
    return p


@pytest.fixture
def controller_copy(work, tmp_path):
    p = tmp_path / "CONTROLLER.json"
    shutil.copy(work["controller"], p)
    return p


def edited(src: Path, dst: Path, edit) -> Path:
    doc = json.loads(Path(src).read_text())
    edit(doc)
    return write_json(dst, doc)


# --------------------------------------------------------------------------------------------------- success + --json

def test_fixture_summaries_are_single_json_objects(work):
    s = work["summaries"]
    for ax in "yz":
        assert s[f"dyn_{ax}"]["axis"] == ax and s[f"dyn_{ax}"]["orders"] == {"zeros": 2, "poles": 2}
        assert s[f"hys_{ax}"]["axis"] == ax and s[f"hys_{ax}"]["invertible"] is True
    assert s["synth"]["meets_spec"] is True and set(s["synth"]["axes"]) == {"y", "z"}
    model = json.loads(work["model"].read_text())
    assert model["schema"] == "piezo-ident/model" and model["version"] == 1
    for ax in "yz":
        assert {"hysteresis", "dynamics"} <= set(model["axes"][ax])
    ctrl = json.loads(work["controller"].read_text())
    assert ctrl["schema"] == "piezo-ident/controller" and ctrl["version"] == 3   # synth-imc: limits in the loop
    for ax in "yz":
        assert ctrl["axes"][ax]["internal_model"]["b"][0] == 0.0
        assert ctrl["axes"][ax]["imc_controller"]["a"][0] == 1.0


def test_validate_json_passes_exit_0(work):
    res = run(["validate", work["controller"], "--model", work["model"], "--json"])
    assert res.exit_code == 0, res.stderr
    out = one_json(res)
    assert out["passed"] is True and out["reasons"] == []


def test_validate_missed_spec_exit_1_still_one_json(work):
    """A tighter spec than the design: exit 1 (result misses a stated target), JSON still printed."""
    res = run(["validate", work["controller"], "--model", work["model"], "--settling-time", "0.005", "--json"])
    assert res.exit_code == 1, (res.stdout, res.stderr)
    out = one_json(res)
    assert out["passed"] is False and len(out["reasons"]) >= 2
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("fmt", ["json", "c", "matlab"])
def test_export_json_summary_and_files(work, tmp_path, fmt):
    dest = tmp_path / {"json": "ctrl.json", "c": "csrc", "matlab": "ctrl.m"}[fmt]
    res = run(["export", work["controller"], "--format", fmt, "-o", dest, "--json"])
    assert res.exit_code == 0, res.stderr
    out = one_json(res)
    assert out["format"] == fmt and out["files"]
    for f in out["files"]:
        assert Path(f).is_file() and Path(f).stat().st_size > 0
    if fmt == "json":
        assert json.loads(dest.read_text())["axes"].keys() == {"y", "z"}


def test_synth_imc_text_mode_and_sample_time_option(work, tmp_path):
    out = tmp_path / "c1ms.json"
    res = run(["synth-imc", work["model"], "--settling-time", "0.02", "--sample-time", "0.001", "-o", out])
    assert res.exit_code == 0, res.stderr
    assert "wrote" in res.stdout
    assert json.loads(out.read_text())["sample_time"] == pytest.approx(0.001)


@pytest.fixture(scope="module")
def small_dataset(work):
    """A recorded plan like the embedded one, a quarter of its length (sweeps 4x faster), for a fast demo."""
    import numpy as np

    from piezo_ident.identify.plan import write_experiment_plan
    from piezo_ident.simulate.plan import simulate_plan

    d = work["dir"] / "small-dataset"
    write_experiment_plan(d, duration=0.25)
    shutil.copy(DATA / "truth.json", d / "truth.json")
    simulate_plan(d, d / "truth.json", np.random.default_rng(0))
    return d


@pytest.fixture(scope="module")
def demo_run(work, small_dataset):
    out = work["dir"] / "demo-out"
    res = run(["demo", "--dataset", small_dataset, "--out", out, "--no-report", "--json"])
    return out, res


@pytest.mark.slow  # a demo on a quarter-length plan: 15-30 s
def test_demo_json_one_object(demo_run):
    out, res = demo_run
    assert res.exit_code == 0, res.stderr
    summary = one_json(res)
    assert summary["passed"] is True
    for key in ("model", "controller", "static_controller"):
        assert Path(summary[key]).is_file()


# --------------------------------------------------------------------------------------------------- fit-* merge

def _rich_model(work, tmp_path) -> Path:
    doc = json.loads(work["model"].read_text())
    doc["notes"] = "bench 3, 2026-12-13"
    doc["axes"]["y"]["sensor"] = {"noise_std_um": 0.5, "custom": [1, 2]}
    doc["axes"]["z"]["mine"] = {"a": 1}
    doc["axes"]["z"]["coupling"] = {"y": {"dynamics": {"gain": 1.0, "zeros": [], "poles": [[-100.0, 0.0]]}}}
    return write_json(tmp_path / "RICH.json", doc)


def _without(doc: dict, *path) -> dict:
    doc = copy.deepcopy(doc)
    node = doc
    for key in path[:-1]:
        node = node[key]
    node.pop(path[-1])
    return doc


def test_fit_dynamics_replaces_only_its_section(work, tmp_path):
    p = _rich_model(work, tmp_path)
    before = json.loads(p.read_text())
    res = run(["fit-dynamics", STEP["y"], "--axis", "y", "-o", p, "--zeros", "1", "--poles", "2", "--json"])
    assert res.exit_code == 0, res.stderr
    assert one_json(res)["orders"] == {"zeros": 1, "poles": 2}
    after = json.loads(p.read_text())
    assert len(after["axes"]["y"]["dynamics"]["zeros"]) == 1
    assert _without(after, "axes", "y", "dynamics") == _without(before, "axes", "y", "dynamics")


def test_fit_hysteresis_replaces_only_its_section(work, tmp_path):
    p = _rich_model(work, tmp_path)
    before = json.loads(p.read_text())
    res = run(["fit-hysteresis", work["sines"]["z"], "--axis", "z", "-o", p, "--operators", "5", "--json"])
    assert res.exit_code == 0, res.stderr
    assert one_json(res)["n_operators"] == 5
    after = json.loads(p.read_text())
    assert len(after["axes"]["z"]["hysteresis"]["radii"]) == 5
    assert _without(after, "axes", "z", "hysteresis") == _without(before, "axes", "z", "hysteresis")


# --------------------------------------------------------------------------------------------------- bad input: fit-*

FIT_DATA_CASES = {
    "missing file": ("nope.csv", "does not exist"),
    "directory": ("adir", "directory"),
    "empty file": ("empty.csv", "empty"),
    "non-numeric cell": ("nonnumeric.csv", "non-numeric"),
    "NaN cell": ("nancell.csv", "row 60"),
    "empty cell": ("emptycell.csv", "row 60"),
    "inf cell": ("infcell.csv", "infinite"),
}


@pytest.mark.parametrize("command", ["fit-dynamics", "fit-hysteresis"])
@pytest.mark.parametrize("case", list(FIT_DATA_CASES))
def test_fit_bad_recording(work, model_copy, command, case):
    name, needle = FIT_DATA_CASES[case]
    msg = bad([command, work["dir"] / name, "--axis", "y", "-o", model_copy], model_copy, contains=needle)
    if case == "non-numeric cell":
        assert "'y'" in msg and "row 50" in msg  # names the column and the bad row


def _data(work, command, ax="y"):
    return STEP[ax] if command == "fit-dynamics" else work["sines"][ax]


@pytest.mark.parametrize("command", ["fit-dynamics", "fit-hysteresis"])
@pytest.mark.parametrize("extra,needle", [
    (["--axis", "1x"], "--axis"),
    (["--axis", "x"], "no column 'u_x'"),          # any name is an axis; this recording has none of x
    (["--axis", "y", "--bogus"], "--bogus"),
    (["--axis", "y", "--output-unit", "inch"], "--output-unit"),
    (["--axis", "y", "--input-col", "volts"], "volts"),
    (["--axis", "y", "--time-col", "none"], "sample time"),
    (["--axis", "y", "--time-col", "none", "--sample-time", "0"], "positive"),
    (["--axis", "y", "--sample-time", "-2e-4"], "positive"),
    (["--axis", "y", "--time-col", "none", "--sample-time", "nan"], "positive"),
    (["--axis", "y", "--validate", "nope.csv"], "does not exist"),
])
def test_fit_bad_options(work, model_copy, command, extra, needle):
    extra = [str(work["dir"] / e) if e == "nope.csv" else e for e in extra]
    bad([command, _data(work, command), "-o", model_copy] + extra, model_copy, contains=needle)


@pytest.mark.parametrize("command", ["fit-dynamics", "fit-hysteresis"])
def test_fit_unexcited_input(work, model_copy, command):
    """The other axis' recording for --axis y: u_y never moves."""
    bad([command, _data(work, command, "z"), "--axis", "y", "-o", model_copy], model_copy, contains="u_y")


@pytest.mark.parametrize("zp", [("5", "1"), ("-1", "2"), ("2", "0")])
def test_fit_dynamics_bad_orders(work, model_copy, zp):
    bad(["fit-dynamics", STEP["y"], "--axis", "y", "-o", model_copy, "--zeros", zp[0], "--poles", zp[1]],
        model_copy)


def test_fit_dynamics_on_a_sine_has_no_step(work, model_copy):
    bad(["fit-dynamics", work["sines"]["y"], "--axis", "y", "-o", model_copy], model_copy, contains="step")


def test_fit_dynamics_nonuniform_time(work, tmp_path, model_copy):
    with gzip.open(STEP["y"], "rt") as fh:
        rows = fh.read().splitlines()
    cells = rows[100].split(",")
    cells[0] = repr(float(cells[0]) + 1e-4)
    p = tmp_path / "jitter.csv"
    p.write_text("\n".join(rows[:100] + [",".join(cells)] + rows[101:]) + "\n")
    msg = bad(["fit-dynamics", p, "--axis", "y", "-o", model_copy], model_copy, contains="uniform")
    assert "'t'" in msg and "row" in msg


@pytest.mark.parametrize("ops,needle", [("0", "between"), ("abc", "whole number"), ("-3", "between"),
                                        ("100000", "between"), ("2.5", "--operators")])
def test_fit_hysteresis_bad_operators(work, model_copy, ops, needle):
    bad(["fit-hysteresis", work["sines"]["y"], "--axis", "y", "-o", model_copy, "--operators", ops],
        model_copy, contains=needle)


def test_fit_hysteresis_on_a_step_is_not_exciting(work, model_copy):
    bad(["fit-hysteresis", STEP["y"], "--axis", "y", "-o", model_copy], model_copy, contains="direction")


@pytest.mark.parametrize("command", ["fit-dynamics", "fit-hysteresis"])
@pytest.mark.parametrize("existing,needle", [("notjson.json", "not valid JSON"),
                                             ("other_schema.json", "not a piezo-ident model"),
                                             ("version99.json", "version 99"),
                                             ("list.json", "JSON object")])
def test_fit_refuses_foreign_model_file(work, tmp_path, command, existing, needle):
    target = tmp_path / "MODEL.json"
    shutil.copy(work["dir"] / existing, target)
    bad([command, _data(work, command), "--axis", "y", "-o", target], target, contains=needle)


@pytest.mark.parametrize("command", ["fit-dynamics", "fit-hysteresis"])
def test_fit_output_in_missing_directory(work, tmp_path, command):
    target = tmp_path / "nodir" / "MODEL.json"
    bad([command, _data(work, command), "--axis", "y", "-o", target], contains="does not exist")
    assert not (tmp_path / "nodir").exists()


@pytest.mark.parametrize("command", ["fit-dynamics", "fit-hysteresis"])
def test_fit_output_is_a_directory(work, tmp_path, command):
    bad([command, _data(work, command), "--axis", "y", "-o", work["dir"] / "adir"])


@pytest.mark.parametrize("command", ["fit-dynamics", "fit-hysteresis"])
def test_fit_output_under_a_file_fails_cleanly(work, tmp_path, command):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    g = Guard(blocker)
    bad([command, _data(work, command), "--axis", "y", "-o", blocker / "MODEL.json"])
    g.check()


def test_output_under_a_file_says_not_a_directory(work, tmp_path):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    msg = bad(["fit-dynamics", STEP["y"], "--axis", "y", "-o", blocker / "MODEL.json"])
    assert "not a directory" in msg


# --------------------------------------------------------------------------------------------------- synth-imc

def _drop(*path):
    def edit(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
    return edit


@pytest.mark.parametrize("edit,needle", [
    (_drop("axes", "z", "dynamics"), "no dynamics for axis z"),
    (_drop("axes", "y", "hysteresis"), "no hysteresis for axis y"),
    (lambda d: d["axes"]["y"]["hysteresis"]["weights"].__setitem__(0, -0.5), "inverted"),
    (lambda d: d["axes"]["y"]["hysteresis"]["radii"].__setitem__(1, -1.0), "non-negative"),
    (lambda d: d["axes"]["y"]["hysteresis"]["weights"].__setitem__(0, "x"), 'weights/0: "x" is not a number'),
    (lambda d: d["axes"]["y"]["dynamics"].update(poles=[[100.0, 0.0], [-172.0, 0.0]], gain=None), "stable"),
    (lambda d: d["axes"]["y"]["dynamics"].update(poles="abc"), 'poles: "abc" is not an array'),
    (lambda d: d.__setitem__("axes", [1]), "axes"),
    (lambda d: d.pop("schema"), "not a piezo-ident model"),
    (lambda d: d.__setitem__("version", "1"), "version"),
])
def test_synth_imc_incomplete_or_broken_model(work, tmp_path, controller_copy, edit, needle):
    m = edited(work["model"], tmp_path / "M.json", edit)
    bad(["synth-imc", m, "--settling-time", "0.02", "-o", controller_copy], controller_copy, contains=needle)


@pytest.mark.parametrize("existing,needle", [("notjson.json", "not valid JSON"), ("nope.json", "does not exist"),
                                             ("other_schema.json", "not a piezo-ident model"),
                                             ("version99.json", "version 99"), ("list.json", "JSON object")])
def test_synth_imc_foreign_model(work, controller_copy, existing, needle):
    bad(["synth-imc", work["dir"] / existing, "--settling-time", "0.02", "-o", controller_copy], controller_copy,
        contains=needle)


@pytest.mark.parametrize("ts", ["1e-6", "-1", "0", "nan", "inf", "-inf", "1e-3", "abc"])
def test_synth_imc_bad_settling_time(work, controller_copy, ts):
    bad(["synth-imc", work["model"], "--settling-time", ts, "-o", controller_copy], controller_copy)


@pytest.mark.parametrize("opt,val", [("--sample-time", "0"), ("--sample-time", "-1"), ("--sample-time", "nan"),
                                     ("--sample-time", "1"), ("--settling-band", "0"), ("--settling-band", "2"),
                                     ("--design", "foo")])
def test_synth_imc_bad_options(work, controller_copy, opt, val):
    bad(["synth-imc", work["model"], "--settling-time", "0.02", opt, val, "-o", controller_copy], controller_copy)


def test_synth_imc_missing_settling_time(work, controller_copy):
    bad(["synth-imc", work["model"], "-o", controller_copy], controller_copy, contains="--settling-time")


@pytest.mark.parametrize("where", ["nodir/c.json", "afile/c.json", "adir"])
def test_synth_imc_unwritable_output(work, tmp_path, where):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    listing = sorted(p.name for p in tmp_path.iterdir())
    bad(["synth-imc", work["model"], "--settling-time", "0.02", "-o", tmp_path / where])
    assert sorted(p.name for p in tmp_path.iterdir()) == listing


def test_synth_imc_absurdly_long_settling_time(work, controller_copy):
    bad(["synth-imc", work["model"], "--settling-time", "1e6", "-o", controller_copy], controller_copy)


def test_synth_imc_bad_model_value_names_the_axis(work, tmp_path, controller_copy):
    m = edited(work["model"], tmp_path / "M.json",
               lambda d: d["axes"]["z"]["hysteresis"]["weights"].__setitem__(0, math.nan))
    msg = bad(["synth-imc", m, "--settling-time", "0.02", "-o", controller_copy], controller_copy)
    assert "axis z" in msg or "M.json" in msg


# --------------------------------------------------------------------------------------------------- validate

BROKEN_CONTROLLERS = {
    "internal_model b[0] != 0": (lambda d: d["axes"]["y"]["internal_model"]["b"].__setitem__(0, 0.5),
                                 "internal_model/b/0"),
    "imc_controller a[0] != 1": (lambda d: d["axes"]["y"]["imc_controller"]["a"].__setitem__(0, 2.0),
                                 "imc_controller/a/0"),
    "internal_model a[0] != 1": (lambda d: d["axes"]["z"]["internal_model"]["a"].__setitem__(0, 2.0),
                                 "internal_model/a/0"),
    "missing axis z": (_drop("axes", "z"), "z"),
    "missing compensator": (_drop("axes", "y", "compensator"), "compensator"),
    "missing imc_controller": (_drop("axes", "y", "imc_controller"), "imc_controller"),
    "radii/weights mismatch": (lambda d: d["axes"]["y"]["compensator"]["radii"].pop(), "radii"),
    "string weight": (lambda d: d["axes"]["y"]["compensator"]["weights"].__setitem__(0, "x"), "weights"),
    "inverted voltage limits": (lambda d: d["axes"]["y"].__setitem__("voltage_limits", [10, -10]),
                                "voltage_limits"),
    "negative sample time": (lambda d: d.__setitem__("sample_time", -1), "sample_time"),
    "no axes": (lambda d: d.__setitem__("axes", {}), "axes"),
    "other schema": (lambda d: d.__setitem__("schema", "x/y"), "not a piezo-ident controller"),
    "version 7": (lambda d: d.__setitem__("version", 7), "version 7"),
}


@pytest.mark.parametrize("case", list(BROKEN_CONTROLLERS))
def test_validate_broken_controller(work, tmp_path, case):
    edit, needle = BROKEN_CONTROLLERS[case]
    c = edited(work["controller"], tmp_path / "C.json", edit)
    bad(["validate", c, "--model", work["model"]], contains=needle)


@pytest.mark.parametrize("existing,needle", [("notjson.json", "not valid JSON"), ("list.json", "JSON object"),
                                             ("nope.json", "does not exist")])
def test_validate_controller_not_a_controller(work, existing, needle):
    bad(["validate", work["dir"] / existing, "--model", work["model"]], contains=needle)


@pytest.mark.parametrize("existing,needle", [("notjson.json", "not valid JSON"),
                                             ("other_schema.json", "not a piezo-ident model"),
                                             ("version99.json", "version 99"), ("nope.json", "does not exist")])
def test_validate_bad_model(work, existing, needle):
    bad(["validate", work["controller"], "--model", work["dir"] / existing], contains=needle)


def test_validate_model_lacking_an_axis_part(work, tmp_path):
    m = edited(work["model"], tmp_path / "M.json", _drop("axes", "z", "dynamics"))
    bad(["validate", work["controller"], "--model", m], contains="axis z")


def test_validate_controller_of_another_sample_time(work, tmp_path):
    c = tmp_path / "c1ms.json"
    assert run(["synth-imc", work["model"], "--settling-time", "0.02", "--sample-time", "0.001", "-o", c]
               ).exit_code == 0
    bad(["validate", c, "--model", work["model"]], contains="sample time")
    res = run(["validate", c, "--model", work["model"], "--resample", "--json"])
    assert res.exit_code == 0, res.stderr
    assert one_json(res)["sample_time_s"] == pytest.approx(0.001)


@pytest.mark.parametrize("opt,val", [("--settling-time", "-1"), ("--settling-time", "nan"),
                                     ("--settling-band", "3"), ("--seed", "abc")])
def test_validate_bad_options(work, opt, val):
    bad(["validate", work["controller"], "--model", work["model"], opt, val])


def test_validate_nan_settling_time_message(work):
    msg = bad(["validate", work["controller"], "--model", work["model"], "--settling-time", "nan"])
    assert "positive" in msg or "finite" in msg


NAN_CONTROLLER = {
    "offset": lambda d: d["axes"]["y"]["compensator"].__setitem__("offset", math.nan),
    "initial_state": lambda d: d["axes"]["z"]["compensator"]["initial_state"].__setitem__(1, math.nan),
}

@pytest.mark.parametrize("field", list(NAN_CONTROLLER))
@pytest.mark.parametrize("command", ["validate", "export-c", "export-json"])
def test_controller_with_nan_is_bad_input(work, tmp_path, command, field):
    c = edited(work["controller"], tmp_path / "C.json", NAN_CONTROLLER[field])
    assert "NaN" in c.read_text()
    if command == "validate":
        args = ["validate", c, "--model", work["model"]]
    else:
        args = ["export", c, "--format", command.split("-")[1], "-o", tmp_path / "out"]
    bad(args)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("field", ["weights", "radii"])
def test_controller_with_nan_weights_is_bad_input(work, tmp_path, field):
    c = edited(work["controller"], tmp_path / "C.json",
               lambda d: d["axes"]["z"]["compensator"][field].__setitem__(1, math.nan))
    # a NaN literal is refused when the file is read, naming the file
    bad(["validate", c, "--model", work["model"]], contains="NaN")
    bad(["export", c, "--format", "c", "-o", tmp_path / "out"], contains="NaN")


def test_model_with_nan_offset_is_refused_by_name(work, tmp_path, controller_copy):
    m = edited(work["model"], tmp_path / "M.json",
               lambda d: d["axes"]["z"]["hysteresis"].__setitem__("offset", math.nan))
    for args in (["synth-imc", m, "--settling-time", "0.02", "-o", controller_copy],
                 ["validate", work["controller"], "--model", m]):
        msg = bad(args, controller_copy)
        assert "nan" in msg.lower() or "finite" in msg.lower(), msg


def test_validate_report_under_a_file(work, tmp_path):
    (tmp_path / "afile").write_text("x")
    bad(["validate", work["controller"], "--model", work["model"], "--report", tmp_path / "afile" / "rep"])
    bad(["validate", work["controller"], "--model", work["model"], "--report", tmp_path / "afile"])


# --------------------------------------------------------------------------------------------------- export

@pytest.mark.parametrize("fmt", ["json", "c", "matlab"])
def test_export_under_a_file(work, tmp_path, fmt):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    g = Guard(blocker)
    bad(["export", work["controller"], "--format", fmt, "-o", blocker / "out"])
    g.check()


@pytest.mark.parametrize("fmt", ["json", "matlab"])
def test_export_file_in_missing_directory(work, tmp_path, fmt):
    bad(["export", work["controller"], "--format", fmt, "-o", tmp_path / "nodir" / "sub" / "x.out"],
        contains="does not exist")
    assert not (tmp_path / "nodir").exists()


def test_export_c_creates_missing_directory(work, tmp_path):
    """Documented: for --format c, PATH is a directory, created if missing."""
    res = run(["export", work["controller"], "--format", "c", "-o", tmp_path / "a" / "b", "--json"])
    assert res.exit_code == 0, res.stderr
    assert {Path(f).name for f in one_json(res)["files"]} == {"piezo_controller.h", "piezo_controller.c"}


@pytest.mark.parametrize("fmt", ["json", "c", "matlab"])
def test_export_broken_controller_leaves_existing_output(work, tmp_path, fmt):
    c = edited(work["controller"], tmp_path / "C.json", BROKEN_CONTROLLERS["internal_model b[0] != 0"][0])
    if fmt == "c":
        dest = tmp_path / "csrc"
        dest.mkdir()
        (dest / "piezo_controller.c").write_text("/* previous */\n")
        guard = dest / "piezo_controller.c"
    else:
        dest = guard = tmp_path / ("x.json" if fmt == "json" else "x.m")
        dest.write_text("previous\n")
    bad(["export", c, "--format", fmt, "-o", dest], guard, contains="internal_model/b/0")


@pytest.mark.parametrize("args,needle", [
    (["--format", "pdf"], "--format"),
    (["--format", "json", "--float"], "--float"),
    (["--format", "c"], "-o"),
])
def test_export_usage_errors(work, tmp_path, args, needle):
    out = [] if needle == "-o" else ["-o", tmp_path / "x"]
    bad(["export", work["controller"]] + args + out, contains=needle)


def test_export_missing_controller(work, tmp_path):
    bad(["export", tmp_path / "nope.json", "--format", "json", "-o", tmp_path / "x"], contains="does not exist")
    bad(["export", work["dir"] / "adir", "--format", "json", "-o", tmp_path / "x"], contains="directory")


# --------------------------------------------------------------------------------------------------- demo

def test_demo_bad_locations(work, tmp_path):
    (tmp_path / "afile").write_text("x")
    bad(["demo", "--out", tmp_path / "afile"])
    bad(["demo", "--dataset", work["dir"] / "adir", "--out", tmp_path / "o"], contains="has no plan.json")
    bad(["demo", "--dataset", tmp_path / "nope", "--out", tmp_path / "o"])


@pytest.mark.slow  # a demo on a quarter-length plan: 15-30 s
def test_demo_bad_settling_time_leaves_previous_output(demo_run, small_dataset, monkeypatch):
    import piezo_ident.pipeline

    out, first = demo_run
    assert first.exit_code == 0
    guards = [Guard(out / n) for n in ("model.json", "controller.json", "controller_static.json",
                                       "controller_decentralised.json")]

    def chain(*args, **kw):
        raise AssertionError("an invalid spec should be refused before any fitting")

    monkeypatch.setattr(piezo_ident.pipeline, "_run", chain)      # the chain's work, after the spec check
    bad(["demo", "--dataset", small_dataset, "--out", out, "--no-report", "--settling-time", "-1"])
    for g in guards:
        g.check()


def test_demo_bad_settling_time_is_clean_bad_input(work, tmp_path):
    """Whatever it leaves behind today, a nonsense spec is exit 2 with one sentence."""
    bad(["demo", "--out", tmp_path / "o", "--settling-time", "abc"])


# --------------------------------------------------------------------------------------------------- real process

def _script(*args, **kw):
    return subprocess.run([str(SCRIPT), *map(str, args)], capture_output=True, text=True, timeout=120, **kw)


@pytest.fixture(scope="module")
def script():
    if not SCRIPT.exists():
        pytest.skip(f"console script not installed at {SCRIPT}")
    return SCRIPT


def test_help_through_the_console_script(script):
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        p = _script("--help")
        best = min(best, time.perf_counter() - t0)
        assert p.returncode == 0 and "fit-hysteresis" in p.stdout
    # the start-up time is benchmarks/run.py's; the imports behind it are test_foundation's
    print(f"piezo-ident --help: best of 3 = {best * 1e3:.0f} ms")


def test_cli_import_is_light():
    code = ("import sys, piezo_ident.cli.main\n"
            "heavy = ('scipy', 'cvxpy', 'control', 'matplotlib', 'pandas', 'numba')\n"
            "print(','.join(m for m in heavy if m in sys.modules))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "", f"heavy modules imported by the CLI at startup: {p.stdout.strip()}"


@pytest.mark.parametrize("command", ["fit-hysteresis", "fit-dynamics", "synth-imc", "validate", "export", "demo"])
def test_subcommand_help_in_process(command):
    res = run([command, "--help"])
    assert res.exit_code == 0 and "--json" in res.stdout


def test_real_process_bad_input(script, work, tmp_path):
    target = tmp_path / "MODEL.json"
    shutil.copy(work["model"], target)
    g = Guard(target)
    cases = [
        (["fit-dynamics", tmp_path / "nope.csv", "--axis", "y", "-o", target], "does not exist"),
        (["fit-dynamics", work["dir"] / "nonnumeric.csv", "--axis", "y", "-o", target, "--json"], "row 50"),
        (["synth-imc", target, "--settling-time", "nan", "-o", tmp_path / "c.json"], "positive"),
        (["fit-dynamics", STEP["y"], "--axis", "1x", "-o", target], "--axis"),
        (["no-such-command"], "no such command"),
    ]
    for args, needle in cases:
        p = _script(*args)
        assert p.returncode == 2, (args, p.returncode, p.stderr)
        assert "Traceback" not in p.stderr, (args, p.stderr)
        errors = [line for line in p.stderr.splitlines() if line.startswith("Error: ")]
        assert len(errors) == 1 and needle.lower() in errors[0].lower(), (args, p.stderr)
        # with --json the sentence is also the one JSON object on stdout
        assert p.stdout == ("" if "--json" not in args else json.dumps({"error": errors[0][len("Error: "):]}) + "\n"), \
            (args, p.stdout)
    g.check()
    assert not (tmp_path / "c.json").exists()


def test_real_process_json_success(script, work, tmp_path):
    p = _script("export", work["controller"], "--format", "json", "-o", tmp_path / "n.json", "--json")
    assert p.returncode == 0, p.stderr
    assert len(p.stdout.strip().splitlines()) == 1
    assert json.loads(p.stdout)["format"] == "json"
    p = _script("validate", work["controller"], "--model", work["model"], "--settling-time", "0.005", "--json")
    assert p.returncode == 1, p.stderr
    assert json.loads(p.stdout)["passed"] is False and "Traceback" not in p.stderr
