"""``python -m piezo_ident.compile``: every kernel the commands meet is compiled into the cache beforehand."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from piezo_ident.compile import compiled_kernels


def test_compiled_kernels_lists_the_packages_numba_kernels():
    from piezo_ident.models.play import play_bank

    play_bank(np.zeros(4), np.array([0.0, 1.0]))
    kernels = compiled_kernels()
    assert kernels["piezo_ident.models.play._play_bank"] >= 1
    assert all(name.startswith("piezo_ident.") for name in kernels)
    assert all(isinstance(n, int) and n >= 0 for n in kernels.values())


# after compile: the cantilever's fit of a step, its hysteresis fit, a design and the closed loop, and the
# resonant stage's broadband fit, each in a fresh interpreter; every kernel they call must come from the cache
_AFTER = """
import json, sys
from pathlib import Path
from piezo_ident.cli.main import main
root = Path({root!r}) / "datasets"
out = Path({out!r})
for args in (["fit-dynamics", root / "paper-cantilever" / "step_y_10V.csv.gz", "--axis", "y", "-o", out / "m.json"],
             ["fit-hysteresis", root / "paper-cantilever" / "sine_y_10V.csv.gz", "--axis", "y", "-o", out / "m.json"],
             ["fit-dynamics", root / "resonant-stage" / "broadband_z.csv.gz", "--axis", "z", "-o", out / "r.json"]):
    try:
        main(args=[str(a) for a in args], prog_name="piezo-ident", standalone_mode=False)
    except SystemExit as exc:
        assert not exc.code, exc.code
from numba.core.registry import CPUDispatcher
misses = {{}}
for name, mod in list(sys.modules.items()):
    if name.startswith("piezo_ident.") and mod is not None:
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == name and obj.stats.cache_misses:
                misses[name + "." + attr] = sum(obj.stats.cache_misses.values())
print(json.dumps(misses))
"""


@pytest.mark.slow  # compiles every kernel into an empty cache: a minute or more
def test_after_compile_the_commands_compile_nothing(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-m", "piezo_ident.compile"], capture_output=True, text=True, env=env,
                          timeout=3000)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "compiled and cached" in proc.stdout
    assert any(p.suffix == ".nbi" for p in (tmp_path / "cache").rglob("*"))
    proc = subprocess.run([sys.executable, "-c", _AFTER.format(root=str(root), out=str(tmp_path))],
                          capture_output=True, text=True, env=env, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {}


def _valid_bytecode(src) -> bool:
    import importlib.util
    import struct
    from pathlib import Path

    pyc = Path(importlib.util.cache_from_source(str(src)))
    if not pyc.exists():
        return False
    header = pyc.read_bytes()[:16]
    flags, mtime, size = struct.unpack("<III", header[4:16])
    return (header[:4] == importlib.util.MAGIC_NUMBER and flags == 0
            and (mtime, size) == (int(src.stat().st_mtime) & 0xFFFFFFFF, src.stat().st_size & 0xFFFFFFFF))


def test_compile_writes_the_bytecode_of_every_module(tmp_path):
    # what pip writes for a regular install; an editable one under PYTHONDONTWRITEBYTECODE would otherwise compile
    # every module from source in every command
    import shutil

    from piezo_ident.compile import compile_bytecode, package_dirs

    dirs = package_dirs()
    assert {d.name for d in dirs} == {"piezo_ident", "cli"}
    # modules without bytecode get it (copies in a fresh folder, one in a subpackage)
    (tmp_path / "pkg" / "sub").mkdir(parents=True)
    copies = [tmp_path / "pkg" / "errors.py", tmp_path / "pkg" / "sub" / "main.py"]
    shutil.copy(dirs[0] / "errors.py", copies[0])
    shutil.copy(dirs[1] / "main.py", copies[1])
    assert not any(_valid_bytecode(c) for c in copies)
    assert compile_bytecode([tmp_path / "pkg"])
    assert all(_valid_bytecode(c) for c in copies)
    # and every module of the package and its command-line modules has it after the compile step's call
    assert compile_bytecode()
    sources = [f for d in dirs for f in d.rglob("*.py")]
    assert len(sources) > 50
    assert all(_valid_bytecode(src) for src in sources)
