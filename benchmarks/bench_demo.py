"""Benchmark: ``piezo-ident demo`` end to end (fresh process), stage by stage.

The demo's own progress lines carry the time since it started; the stages are read from them:
excite + simulate-plan, fit-all (both inputs, the second in another interpreter), synth-imc + validate +
export, the cantilever's report, and the resonant stage's chain (run beside the cantilever's in another
interpreter: its own duration, from its last line).  Wall and CPU time (the demo and every interpreter it
started) and the machine's load average before and after are recorded.  The baseline, measured in the same
run: a fresh interpreter importing what every process of the demo imports (numpy, scipy.optimize,
scipy.signal, pandas, numba, cvxpy, matplotlib.pyplot), the floor each of them pays before any work.

Goal (issue #10): the demo within 15 s on an idle 2-core machine.

The first run on a fresh installation (:func:`run_first`, ``--first``): numba compiles every kernel the
first time it runs and caches it; the demo with an empty cache (``NUMBA_CACHE_DIR`` pointed at a new
folder: what a fresh installation has) against the same demo again (the cache filled: the warm run), and
the set-up's ``python -m piezo_ident.compile`` into another new cache followed by the demo.  Goal (issue
19): the first demo at most 2x the warm one.

Run ``python benchmarks/bench_demo.py`` (prints a table; ``--first`` the first-run comparison) or call
:func:`run` / :func:`run_first`.
"""

from __future__ import annotations

import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

IMPORTS = ("import os; os.environ.setdefault('OPENBLAS_NUM_THREADS', '1'); import numpy, scipy.optimize, "
           "scipy.signal, pandas, numba, cvxpy, matplotlib; matplotlib.use('Agg'); import matplotlib.pyplot")
LINE = re.compile(r"^\[\s*([0-9.]+) s\] (.*)$")
GOAL_SECONDS = 15.0


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _timed(cmd: list[str], env: dict | None = None) -> tuple[float, float, subprocess.CompletedProcess]:
    cpu0, t0 = _children_cpu(), time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    return time.perf_counter() - t0, _children_cpu() - cpu0, proc


def stages(stdout: str) -> dict:
    """The stages' durations in s from the demo's progress lines (module docstring)."""
    marks = [(float(m.group(1)), m.group(2)) for m in map(LINE.match, stdout.splitlines()) if m]
    ends = {}
    for t, text in marks:
        if text.startswith("excite"):
            ends.setdefault("excite + simulate-plan", t)
        elif text.startswith("fit-all"):
            ends["fit-all"] = t
        elif text.startswith(("synth-imc", "validate", "export")) and "report" not in ends:
            ends["synth-imc, validate, export"] = t
        elif text.startswith("report:") and "resonant-stage" not in text:
            ends.setdefault("report", t)
    out, last = {}, 0.0
    for name in ("excite + simulate-plan", "fit-all", "synth-imc, validate, export", "report"):
        if name in ends:
            out[name], last = ends[name] - last, ends[name]
    took = re.search(r"the second device's chain took ([0-9.]+) s", stdout)
    if took:
        out["resonant stage (beside, its own time)"] = float(took.group(1))
    return out


def run(cli: list[str], report: bool = True, repeat_baseline: int = 3) -> dict:
    """One demo, fresh process, into a temporary folder; the import floor measured in the same run.

    Returns
    -------
    dict
        ``seconds`` (wall), ``cpu_seconds`` (the demo and its other interpreters), ``load_before`` and
        ``load_after`` (1-minute load average), ``stages`` (s), ``baseline``, ``baseline_seconds``, ``ratio``
        (wall over the baseline), ``stage_ratios``, ``goal_seconds``, ``cores``.
    """
    base = min(_timed([sys.executable, "-c", IMPORTS])[0] for _ in range(repeat_baseline))
    with tempfile.TemporaryDirectory(prefix="bench_demo_") as tmp:
        load_before = os.getloadavg()[0]
        wall, cpu, proc = _timed(cli + ["demo", "-o", str(Path(tmp) / "demo")] + ([] if report else ["--no-report"]))
        load_after = os.getloadavg()[0]
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"the demo failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    parts = stages(proc.stdout)
    return {"name": "piezo-ident demo" + ("" if report else " --no-report"), "seconds": wall, "cpu_seconds": cpu,
            "load_before": load_before, "load_after": load_after, "cores": os.cpu_count(), "stages": parts,
            "baseline": "python importing numpy, scipy.optimize, scipy.signal, pandas, numba, cvxpy, matplotlib",
            "baseline_seconds": base, "ratio": wall / base,
            "stage_ratios": {k: v / base for k, v in parts.items()}, "goal_seconds": GOAL_SECONDS}


def run_first(cli: list[str], report: bool = True) -> dict:
    """The demo with an empty numba cache, again with the cache it filled, and after ``python -m
    piezo_ident.compile`` into another empty cache (module docstring); fresh processes, wall and CPU seconds.

    Returns
    -------
    dict
        ``cold``, ``warm``, ``compile`` (the set-up step) and ``after_compile``: each ``{"seconds",
        "cpu_seconds"}``; ``cold_over_warm``, ``after_compile_over_warm``, ``load_before``, ``load_after``,
        ``goal_ratio`` (2).
    """
    def timed(cmd, cache):
        wall, cpu, proc = _timed(cmd, env={**os.environ, "NUMBA_CACHE_DIR": cache})
        if proc.returncode not in (0, 1):
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
        return {"seconds": wall, "cpu_seconds": cpu}

    with tempfile.TemporaryDirectory(prefix="bench_first_") as tmp:
        demo = lambda name: cli + ["demo", "-o", str(Path(tmp) / name)] + ([] if report else ["--no-report"])
        load_before = os.getloadavg()[0]
        out = {"cold": timed(demo("cold"), str(Path(tmp) / "cache_a"))}
        out["warm"] = timed(demo("warm"), str(Path(tmp) / "cache_a"))
        out["compile"] = timed([sys.executable, "-m", "piezo_ident.compile"], str(Path(tmp) / "cache_b"))
        out["after_compile"] = timed(demo("after"), str(Path(tmp) / "cache_b"))
        load_after = os.getloadavg()[0]
    out.update(cold_over_warm=out["cold"]["seconds"] / out["warm"]["seconds"],
               after_compile_over_warm=out["after_compile"]["seconds"] / out["warm"]["seconds"],
               load_before=load_before, load_after=load_after, goal_ratio=2.0)
    return out


def main() -> int:
    from run import _cli

    if "--first" in sys.argv[1:]:
        r = run_first(_cli())
        for k in ("cold", "warm", "compile", "after_compile"):
            print(f"{k:14s} {r[k]['seconds']:6.1f} s wall {r[k]['cpu_seconds']:6.1f} s CPU")
        print(f"cold / warm {r['cold_over_warm']:.2f}x, after compile / warm {r['after_compile_over_warm']:.2f}x "
              f"(goal <= {r['goal_ratio']:g}x); load {r['load_before']:.1f} -> {r['load_after']:.1f}")
        return 0
    r = run(_cli())
    print(f"{r['name']}: {r['seconds']:.1f} s wall, {r['cpu_seconds']:.1f} s CPU, load {r['load_before']:.1f} -> "
          f"{r['load_after']:.1f} on {r['cores']} cores (goal {r['goal_seconds']:g} s idle); import floor "
          f"{r['baseline_seconds']:.2f} s ({r['ratio']:.1f}x)")
    for k, v in r["stages"].items():
        print(f"  {k:40s} {v:6.1f} s  {r['stage_ratios'][k]:6.1f}x")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.exit(main())
