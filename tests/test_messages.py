"""The library's messages speak the user's language (issue #11).

Every error raised and every warning given in ``piezo_ident/`` and ``cli/`` is scanned (the literal text of
the first argument of ``raise InputError(...)`` and friends, and of ``warnings.warn(...)``):

* no internal names: no ``snake_case`` identifier (``(start_s)``, ``max_iterations = 1``) other than what a
  user types or reads in the documented files: the keys of the shipped JSON schemas (MODEL.json,
  CONTROLLER.json, plan.json), column names, and the few Python keywords named in hints for Python callers;
* µm in prose: a number followed by ``um`` is written ``µm`` (``um`` stays only as a unit users type,
  e.g. ``--output-unit um`` or a header ``y [um]``).
"""

from __future__ import annotations

import ast
import json
import re
from importlib import resources
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ERRORS = {"InputError", "ModelError", "FitError", "NotFittedError", "PiezoIdentError", "ClickException",
          "UsageError", "BadParameter", "ValueError", "TypeError", "RuntimeError"}
#: names a user types: the columns of a recording or a response file, the paper's references
COLUMNS = {"u_y", "u_z", "y_r", "z_r", "mag_db", "phase_deg", "phase_rad"}
#: Python keywords named in hints for Python callers only (array input, the refinement's budget)
PYTHON_HINTS = {"sample_time_s", "max_nfev"}
#: names in the generated C code the user calls
C_API = re.compile(r"^piezo_controller\w*$")
IDENTIFIER = re.compile(r"(?<![\w./<>\-'\[])[A-Za-z][A-Za-z0-9]*_[A-Za-z0-9_]+")
UM_IN_PROSE = re.compile(r"(\{\}|\d) um\b")


def _schema_keys() -> set[str]:
    keys: set[str] = set()

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "properties" and isinstance(v, dict):
                    keys.update(v)
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    for entry in resources.files("piezo_ident.data").iterdir():
        if entry.name.endswith(".schema.json"):
            walk(json.loads(entry.read_text(encoding="utf-8")))
    return keys


ALLOWED = _schema_keys() | COLUMNS | PYTHON_HINTS


def _text(node) -> list[str]:
    """The literal text of a message expression ({} where a value goes)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, ast.JoinedStr):
        return ["".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)]
    if isinstance(node, ast.BinOp):
        return ["".join(a + b for a, b in zip(_text(node.left) or [""], _text(node.right) or [""]))]
    if isinstance(node, ast.IfExp):
        return _text(node.body) + _text(node.orelse)
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "join":
        return [t for a in node.args for t in _text(a)]
    if isinstance(node, (ast.Tuple, ast.List)):
        return [t for e in node.elts for t in _text(e)]
    return []


def _name(func) -> str:
    return func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""


def problems(source: str, where: str) -> list[str]:
    """What is wrong with the messages in one module's source."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.Call) and node.args and (_name(node.func) in ERRORS or _name(node.func) == "warn")):
            continue
        for text in _text(node.args[0]):
            bad = [t for t in IDENTIFIER.findall(text) if t not in ALLOWED and not C_API.match(t)]
            if bad:
                found.append(f"{where}:{node.lineno}: internal name(s) {bad} in {text[:100]!r}")
            if UM_IN_PROSE.search(text):
                found.append(f"{where}:{node.lineno}: 'um' in prose (write µm) in {text[:100]!r}")
    return found


def test_the_scan_finds_what_it_is_for():
    # the message issue #11 quoted, a parameter shown as it is in Python, and um after a number
    bad = ('raise InputError(f"exclude it with --start {s:.2g} (start_s)")\n'
           'warnings.warn(f"stopped at its budget (max_iterations = {n})", PiezoIdentWarning)\n'
           'raise FitError(f"RMS {e:.3g} um against {n} um of noise")\n')
    found = problems(bad, "example")
    assert len(found) == 3, found
    assert "start_s" in found[0] and "max_iterations" in found[1] and "'um' in prose" in found[2]
    # and lets through what users type or read: options, columns, file keys, units they type
    good = ('raise InputError(f"give --output-unit nm or a header \'y [um]\' (columns u_y, u_z)")\n'
            'raise ModelError(f"axes.{ax}.voltage_limits must be [low, high] in V, not {v}")\n'
            'raise ModelError(f"the hysteresis delay_samples must be >= 0, not {d}")\n'
            'warnings.warn(f"a static gain of {g:.3g} µm/V (e.g. um/V)", PiezoIdentWarning)\n')
    assert problems(good, "example") == []


def test_no_message_of_the_library_uses_internal_names_or_um_in_prose():
    found = []
    for path in sorted([*ROOT.glob("piezo_ident/**/*.py"), *ROOT.glob("cli/*.py")]):
        found += problems(path.read_text(encoding="utf-8"), str(path.relative_to(ROOT)))
    assert not found, "\n".join(found)
