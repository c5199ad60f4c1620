"""Errors of every command (issue #19): with --json one JSON object ``{"error": ...}`` on stdout as well as the
sentence on stderr; an output location that cannot be written is refused before any work, by every command
that writes.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from piezo_ident.cli.main import main

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "datasets" / "paper-cantilever"


def run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def one_error(res) -> str:
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout
    lines = [line for line in res.stderr.splitlines() if not line.startswith("warning: ")]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and lines[0].endswith("."), res.stderr
    return lines[0][len("Error: "):]


def _commands(tmp: Path, missing: Path) -> dict[str, list]:
    """A failing invocation of every command (an input file that does not exist, or a usage error)."""
    return {
        "fit-hysteresis": ["fit-hysteresis", missing, "--axis", "y", "-o", tmp / "m.json"],
        "fit-dynamics": ["fit-dynamics", missing, "--axis", "y", "-o", tmp / "m.json"],
        "synth-imc": ["synth-imc", missing, "--settling-time", "0.02", "-o", tmp / "c.json"],
        "validate": ["validate", missing, "--model", missing],
        "export": ["export", missing, "--format", "json", "-o", tmp / "c2.json"],
        "demo": ["demo", "--dataset", missing, "--out", tmp / "demo"],          # a usage error (click's check)
        "excite": ["excite", "-o", tmp / "plan", "--voltage-limits", "5", "1"],
        "simulate-plan": ["simulate-plan", tmp / "noplan", "--device", missing],
        "fit-all": ["fit-all", tmp / "noplan", "-o", tmp / "m.json"],
    }


@pytest.mark.parametrize("command", ["fit-hysteresis", "fit-dynamics", "synth-imc", "validate", "export", "demo",
                                     "excite", "simulate-plan", "fit-all"])
def test_json_error_on_stdout_and_the_sentence_on_stderr(tmp_path, command):
    args = _commands(tmp_path, tmp_path / "missing.json")[command]
    plain = run(args)
    sentence = one_error(plain)
    assert plain.stdout == ""
    res = run(args + ["--json"])
    assert one_error(res) == sentence
    assert json.loads(res.stdout) == {"error": sentence}
    assert res.stdout.count("\n") == 1                                   # one object, one line
    # --json before the other options too (it is noted first, whatever the order)
    assert json.loads(run([args[0], "--json", *args[1:]]).stdout) == {"error": sentence}


def test_a_usage_error_with_json_is_json_too():
    res = run(["fit-all", "--no-such-option", "--json"])
    sentence = one_error(res)
    assert "--no-such-option" in sentence and json.loads(res.stdout) == {"error": sentence}


@pytest.fixture()
def blocker(tmp_path) -> Path:
    """A regular file where a folder would have to be."""
    p = tmp_path / "a_file"
    p.write_text("not a folder\n")
    return p


def _writers(tmp: Path, blocker: Path, missing: Path) -> dict[str, tuple[list, str]]:
    """Every command that writes, with an unwritable output and an input that does not exist (so that the
    message shows which was checked first) -> the option the message must name."""
    return {
        "fit-hysteresis -o": (["fit-hysteresis", missing, "--axis", "y", "-o", blocker / "m.json"], "--output"),
        "fit-hysteresis --plot": (["fit-hysteresis", missing, "--axis", "y", "-o", tmp / "m.json",
                                   "--plot", blocker / "fig"], "--plot"),
        "fit-dynamics -o": (["fit-dynamics", missing, "--axis", "y", "-o", blocker / "m.json"], "--output"),
        "fit-dynamics --plot": (["fit-dynamics", missing, "--axis", "y", "-o", tmp / "m.json",
                                 "--plot", blocker / "fig"], "--plot"),
        "synth-imc": (["synth-imc", missing, "--settling-time", "0.02", "-o", blocker / "c.json"], "--output"),
        "validate": (["validate", missing, "--model", missing, "--report", blocker / "r"], "--report"),
        "export c": (["export", missing, "--format", "c", "-o", blocker / "fw"], "--output"),
        "export json": (["export", missing, "--format", "json", "-o", blocker / "c.json"], "--output"),
        "demo": (["demo", "--out", blocker / "demo"], "--out"),
        "excite": (["excite", "-o", blocker], "--output"),
        "simulate-plan": (["simulate-plan", blocker / "plan", "--device", missing], "PLAN_DIR"),
        "fit-all -o": (["fit-all", tmp / "noplan", "-o", blocker / "m.json"], "--output"),
        "fit-all --plot": (["fit-all", tmp / "noplan", "-o", tmp / "m.json", "--plot", blocker / "fig"], "--plot"),
    }


@pytest.mark.parametrize("case", ["fit-hysteresis -o", "fit-hysteresis --plot", "fit-dynamics -o",
                                  "fit-dynamics --plot", "synth-imc", "validate", "export c", "export json", "demo",
                                  "excite", "simulate-plan", "fit-all -o", "fit-all --plot"])
def test_an_unwritable_output_is_refused_before_the_work(tmp_path, blocker, case):
    args, option = _writers(tmp_path, blocker, tmp_path / "missing.csv")[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    sentence = one_error(run(args))
    assert sentence.startswith("cannot write") and option in sentence and str(blocker) in sentence, sentence
    assert "missing" not in sentence                       # the input was not even looked at
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert blocker.read_text() == "not a folder\n"


def test_a_folder_that_takes_no_file_is_refused(tmp_path):
    # /proc takes no new file, whoever runs the tests (root included, where permissions would not stop it)
    sentence = one_error(run(["synth-imc", tmp_path / "missing.json", "--settling-time", "0.02",
                              "-o", "/proc/controller.json"]))
    assert sentence.startswith("cannot write --output /proc/controller.json"), sentence
    sentence = one_error(run(["excite", "-o", "/proc/piezo-plan"]))
    assert sentence.startswith("cannot write into --output /proc/piezo-plan"), sentence


def test_a_writable_output_is_left_as_it_was(tmp_path):
    model = tmp_path / "m.json"
    model.write_text("{}")
    one_error(run(["fit-dynamics", tmp_path / "missing.csv", "--axis", "y", "-o", model, "--plot", tmp_path / "f"]))
    assert model.read_text() == "{}" and not (tmp_path / "f").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]     # no probe left behind
