"""The house rules of the package layout, checked on the source tree.

- Imports point down the pipeline only: a module imports from its own stage or an earlier one
  (``errors`` < ``models`` < ``io`` < ``identify`` < ``control`` < ``simulate`` < ``export`` < ``report``
  < ``pipeline`` < ``cli``), lazy imports inside functions included, and no two modules import each other
  (directly or around a circle).
- No module over 700 lines, no class over 250 lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("errors", "models", "io", "identify", "control", "simulate", "export", "report", "pipeline", "cli")
MAX_MODULE_LINES = 700
MAX_CLASS_LINES = 250
# modules being split into packages under issue #10 (strict: an entry must go once its module is small)
PENDING_SPLIT: set[str] = set()


def _modules() -> dict[str, Path]:
    mods = {}
    for path in sorted((ROOT / "piezo_ident").rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    for path in sorted((ROOT / "cli").glob("*.py")):
        name = "piezo_ident.cli" if path.stem == "__init__" else f"piezo_ident.cli.{path.stem}"
        mods[name] = path
    return mods


def _stage(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2:
        return None                              # piezo_ident itself (the version): importable from anywhere
    stage = "pipeline" if parts[1].startswith("pipeline_") else parts[1]   # pipeline_stage: another chain
    return STAGES.index(stage) if stage in STAGES else None


def _package(module: str, path: Path) -> str:
    return module if path.stem == "__init__" else module.rsplit(".", 1)[0]


def _imports(module: str, path: Path, known: set[str]) -> set[str]:
    """The piezo_ident modules ``module`` imports (the most specific known module of each import)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = _package(module, path).split(".")
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module and name.startswith("piezo_ident"):
                found.add(name)
    return found


MODULES = _modules()
GRAPH = {m: _imports(m, p, set(MODULES)) for m, p in MODULES.items()}


def test_every_stage_package_is_named_in_the_stage_order():
    packages = {p.name for p in (ROOT / "piezo_ident").iterdir() if (p / "__init__.py").exists()}
    assert packages - {"data"} <= set(STAGES), packages


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down_the_pipeline(module):
    here = _stage(module)
    if here is None:
        return
    upward = sorted(m for m in GRAPH[module] if (_stage(m) or 0) > here)
    assert not upward, f"{module} (stage {STAGES[here]}) imports a later stage: {upward}"


def test_no_import_cycles():
    # a package's __init__ may gather its own modules; a cycle through it is still a cycle
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(GRAPH.get(m, ())):
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                if not all(c == n or c.startswith(n + ".") for c in cycle):    # a package importing its own modules
                    pytest.fail("import cycle: " + " -> ".join(cycle))
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


@pytest.mark.parametrize("module", [pytest.param(m, marks=pytest.mark.xfail(strict=True, reason="being split"))
                                    if m in PENDING_SPLIT else m for m in sorted(MODULES)])
def test_modules_and_classes_are_small(module):
    path = MODULES[module]
    text = path.read_text()
    n_lines = text.count("\n")
    assert n_lines <= MAX_MODULE_LINES, f"{path.relative_to(ROOT)} has {n_lines} lines (at most {MAX_MODULE_LINES})"
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ClassDef):
            size = node.end_lineno - node.lineno + 1
            assert size <= MAX_CLASS_LINES, (f"class {node.name} of {path.relative_to(ROOT)} has {size} lines "
                                             f"(at most {MAX_CLASS_LINES})")
