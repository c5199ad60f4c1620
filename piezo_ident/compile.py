"""Compile every numba kernel into its on-disk cache once, as a step of the set-up.

    python -m piezo_ident.compile

The play-operator banks, the fits' kernels and the closed loop are compiled by numba the first time they
run and cached beside their modules (``__pycache__/*.nbi`` and ``*.nbc``; ``NUMBA_CACHE_DIR`` moves
them); a later process loads the machine code instead.  Without this step the first command after an
installation pays the compilation of every kernel it meets (the demo: several times its warm time).
:func:`compile_kernels` runs the demo's two chains at small size, without figures, in a temporary folder:
a shortened plan played on the embedded cantilever, fitted, designed for, validated and exported, and the
resonant stage's broadband, frequency-response and hysteresis fits, designs and validation.  These are
the code paths of every command, so every kernel they call is compiled with the argument types the
commands give it.  :func:`compile_bytecode` then writes the Python bytecode of the package and its command-line
modules (``__pycache__/*.pyc``), as pip does when it installs a package: an editable install leaves that to the
first import, which writes nothing where ``PYTHONDONTWRITEBYTECODE`` is set, and every command then compiles
the modules it imports from their source again (about 35 for ``fit-hysteresis``, 0.06-0.08 s).
"""

from __future__ import annotations

import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

#: the shortest plan :func:`piezo_ident.identify.plan.design_plan` designs (a quarter of the default)
SHORT_PLAN = 0.25


def compiled_kernels() -> dict[str, int]:
    """The numba kernels of piezo-ident imported in this interpreter and how many signatures each has compiled.

    Returns
    -------
    dict
        ``"module.function"`` -> number of compiled signatures (0: not compiled in this process).
    """
    from numba.core.registry import CPUDispatcher

    out = {}
    for name, mod in list(sys.modules.items()):
        if not name.startswith("piezo_ident.") or mod is None:
            continue
        for attr, obj in list(vars(mod).items()):
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == name:
                out[f"{name}.{attr}"] = len(obj.signatures)
    return out


def compile_kernels(progress: Callable[[str], None] | None = None) -> dict[str, int]:
    """Run the demo's chains at small size (module docstring) so that every kernel is compiled and cached.

    Parameters
    ----------
    progress : callable, optional
        Called with one line per stage.

    Returns
    -------
    dict
        :func:`compiled_kernels` afterwards.
    """
    import numpy as np

    from piezo_ident.identify.plan import write_experiment_plan
    from piezo_ident.io.files import write_json_atomic
    from piezo_ident.pipeline import run_pipeline
    from piezo_ident.pipeline_stage import run_demo_stage
    from piezo_ident.simulate.dataset import PLAN_SEED
    from piezo_ident.simulate.plan import simulate_plan
    from piezo_ident.simulate.plant import paper_cantilever

    say = progress or (lambda line: None)
    with tempfile.TemporaryDirectory(prefix="piezo_ident_compile_") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")          # the short plan's fits warn of what a full plan would fix
        work = Path(tmp)
        truth = work / "truth.json"
        write_json_atomic(truth, paper_cantilever().to_model())
        plan_dir = work / "plan"
        write_experiment_plan(plan_dir, fmt="mat", compress=False, duration=SHORT_PLAN)
        simulate_plan(plan_dir, truth, np.random.default_rng(PLAN_SEED), compress=False)
        say("the cantilever's chain on a short plan")
        run_pipeline(plan_dir, work / "cantilever", device_model=truth, report=False)
        say("the resonant stage's chain")
        run_demo_stage(work, report=False)
    return compiled_kernels()


def package_dirs() -> list[Path]:
    """The folders of the package and of its command-line modules (``piezo_ident.cli``, found without importing it)."""
    from importlib.util import find_spec

    dirs = []
    for name in ("piezo_ident", "piezo_ident.cli"):
        spec = find_spec(name)
        dirs += [Path(p) for p in (spec.submodule_search_locations or [])]
    return dirs


def compile_bytecode(dirs: list[Path] | None = None) -> bool:
    """Write the bytecode of every module under ``dirs`` (default :func:`package_dirs`; ``compileall``: only where
    it is missing or stale).

    Returns
    -------
    bool
        Whether every module compiled.
    """
    import compileall

    return all([bool(compileall.compile_dir(str(d), quiet=1)) for d in (package_dirs() if dirs is None else dirs)])


def main() -> int:
    """``python -m piezo_ident.compile``: compile, say how long it took and how many kernels."""
    t0 = time.perf_counter()
    kernels = compile_kernels(progress=lambda line: print(f"[{time.perf_counter() - t0:6.1f} s] {line}", flush=True))
    done = sum(1 for n in kernels.values() if n)
    if not compile_bytecode():
        print("piezo-ident: some modules did not compile to bytecode", file=sys.stderr)
        return 1
    print(f"compiled and cached {done} numba kernels and the bytecode in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
