"""The README's Python blocks run as written, from a checkout, in a fresh folder (issue: the example must work)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def python_blocks() -> list[str]:
    """The fenced ```python blocks of README.md, in order."""
    return re.findall(r"^```python\n(.*?)^```", (ROOT / "README.md").read_text(encoding="utf-8"), re.S | re.M)


def test_the_readme_has_a_python_example():
    blocks = python_blocks()
    assert blocks, "README.md has no ```python block"
    for block in blocks:
        compile(block, "README.md", "exec")          # at least valid Python


def test_every_module_the_readme_names_exists():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    import importlib

    for dotted in sorted(set(re.findall(r"`(piezo_ident(?:\.\w+)+)`", text))):
        parts = dotted.split(".")
        for cut in range(len(parts), 0, -1):         # the longest importable prefix, the rest attributes
            try:
                obj = importlib.import_module(".".join(parts[:cut]))
            except ImportError:
                continue
            for name in parts[cut:]:
                assert hasattr(obj, name), f"README names {dotted}, which does not exist"
                obj = getattr(obj, name)
            break
        else:
            pytest.fail(f"README names {dotted}, which does not import")


@pytest.mark.slow
def test_the_readme_python_blocks_run(tmp_path):
    (tmp_path / "datasets").symlink_to(ROOT / "datasets", target_is_directory=True)
    script = tmp_path / "readme_example.py"
    script.write_text("\n\n".join(python_blocks()), encoding="utf-8")
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, env=env,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "controller.json").is_file()
    assert "settle" in proc.stdout
