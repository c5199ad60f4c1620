"""All benchmarks of piezo-ident in one run, as ratios against baselines measured in the same run.

    python benchmarks/run.py            # full sizes, prints tables
    python benchmarks/run.py --json     # one JSON object, for machines
    python benchmarks/run.py --smoke    # small sizes (what CI runs)

Measured:

- the play-operator bank (numba) against a plain C loop compiled in the same run;
- the closed-loop simulation (numba) against a plain C version of the same loop;
- the hysteresis fit's play bank with derivatives through D(s) (2 and 6 poles) against a plain C loop, and
  ``fit-hysteresis`` as the demo runs it (dynamics in MODEL.json, ``--validate``) against a fresh process that
  only imports what the fit needs (bench_hysteresis.py);
- ``fit-hysteresis`` and ``fit-dynamics`` end to end (CLI, fresh process) on the embedded dataset and on a
  1e6-sample recording, against the time to read that recording (pandas) in the same run;
- CLI start-up (``piezo-ident --help``) against a bare ``python -c pass``;
- ``piezo-ident demo`` end to end and stage by stage (bench_demo.py; ``--no-report`` with ``--smoke``) against a
  fresh interpreter importing what each of its processes imports, with the machine's load.

Goals: play bank within 2x of C, loop within 3x of C; issue 19's speed goals, each in ``goals`` with its
baseline of the same run: ``fit-hysteresis`` on 1e5 samples, its own work in-process after its imports (a
second run in the interpreter that ran it once) <= 0.5 s against ``pandas.read_csv`` of the recording,
end to end <= 2 s and on 1e6 samples <= 3 s against a fresh interpreter importing what the fit imports
(bench_hysteresis's floor), ``--help`` <= 0.1 s against ``python -c pass``, the demo (warm numba cache)
<= 15 s against a fresh interpreter importing what each of its processes imports.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))


def _cli() -> list[str]:
    """The console script of the Python running this file (its venv), else the one on PATH."""
    beside = Path(sys.executable).with_name("piezo-ident")
    exe = str(beside) if beside.exists() else shutil.which("piezo-ident")
    return [exe] if exe else [sys.executable, "-m", "piezo_ident.cli.main"]


def _time_cmd(cmd: list[str], repeat: int = 1) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        if proc.returncode not in (0, 1):
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
        best = min(best, dt)
    return best


def bench_startup(repeat: int = 5) -> dict:
    """``piezo-ident --help`` against ``python -c pass`` (fresh processes)."""
    base = _time_cmd([sys.executable, "-c", "pass"], repeat)
    helpt = _time_cmd(_cli() + ["--help"], repeat)
    return {"name": "cli --help", "seconds": helpt, "baseline": "python -c pass", "baseline_seconds": base,
            "ratio": helpt / base, "goal_seconds": 0.1, "ok": helpt <= 0.1}


_IN_PROCESS = """
import json, sys, time
from piezo_ident.cli.main import main
import pandas

def once():
    try:
        main(args={args!r}, prog_name="piezo-ident", standalone_mode=False)
    except SystemExit as exc:
        if exc.code:
            raise
once()                                   # the imports and the kernels' loading from the cache
t0, c0 = time.perf_counter(), time.process_time()
once()
work, cpu = time.perf_counter() - t0, time.process_time() - c0
t0 = time.perf_counter()
pandas.read_csv({path!r})
print(json.dumps({{"seconds": work, "cpu_seconds": cpu, "read_seconds": time.perf_counter() - t0}}))
"""


def bench_in_process(path: Path, repeat: int = 3) -> dict:
    """``fit-hysteresis`` of ``path``: its own work in-process (after its imports; wall and CPU seconds of every
    thread, best of ``repeat`` fresh interpreters), against reading the file with pandas in the same process."""
    with tempfile.TemporaryDirectory() as tmpd:
        args = ["fit-hysteresis", str(path), "--axis", "y", "-o", str(Path(tmpd) / "model.json")]
        best, read, cpu = float("inf"), float("inf"), float("inf")
        for _ in range(repeat):
            proc = subprocess.run([sys.executable, "-c", _IN_PROCESS.format(args=args, path=str(path))],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"fit-hysteresis in-process failed: {proc.stderr.strip()[-800:]}")
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            best, read, cpu = min(best, row["seconds"]), min(read, row["read_seconds"]), min(cpu, row["cpu_seconds"])
    return {"name": f"fit-hysteresis {path.name} in-process, after its imports", "seconds": best, "cpu_seconds": cpu,
            "baseline": "pandas.read_csv of the same file", "baseline_seconds": read, "ratio": best / read}


def goals(result: dict, floor_seconds: float) -> list[dict]:
    """Issue 19's speed goals (module docstring), each with its measure, its baseline and whether it is met."""
    fits = {row["name"]: row for row in result["fits"]}
    sine_1e5 = fits["fit-hysteresis sine_y_10V.csv.gz"]
    sine_long = next(row for name, row in fits.items() if name.startswith("fit-hysteresis sine_long"))
    demo = result["demo"]
    rows = [
        ("fit-hysteresis 1e5 samples, own work (in-process)", result["in_process"]["seconds"], 0.5,
         result["in_process"]["baseline"], result["in_process"]["baseline_seconds"]),
        ("fit-hysteresis 1e5 samples, end to end", sine_1e5["seconds"], 2.0,
         "python importing what the fit imports", floor_seconds),
        (f"fit-hysteresis {sine_long['samples']:.0e} samples, end to end", sine_long["seconds"], 3.0,
         "python importing what the fit imports", floor_seconds),
        ("piezo-ident --help", result["startup"]["seconds"], 0.1, "python -c pass",
         result["startup"]["baseline_seconds"]),
        (demo["name"] + " (warm numba cache)", demo["seconds"], 15.0, demo["baseline"], demo["baseline_seconds"]),
    ]
    return [{"goal": name, "seconds": secs, "goal_seconds": goal, "baseline": base, "baseline_seconds": base_s,
             "ratio": secs / base_s, "goal_ratio": goal / base_s, "met": bool(secs <= goal)}
            for name, secs, goal, base, base_s in rows]


def _long_recordings(tmp: Path, n: int) -> tuple[Path, Path]:
    """A 0.1 Hz sine and a step series of ``n`` samples each, simulated with the paper cantilever."""
    import pandas as pd

    from piezo_ident.simulate.plant import paper_cantilever

    plant = paper_cantilever()
    rng = np.random.default_rng(7)
    t = np.arange(n) * plant.sample_time_s
    u = 10 * np.sin(2 * np.pi * 0.1 * t)
    m = plant.simulate({"y": u, "z": 0 * u}, rng)
    sine = tmp / "sine_long.csv"
    pd.DataFrame({"t": t, "u_y": u, "u_z": 0 * u, "y": m["y"], "z": m["z"]}).to_csv(sine, index=False)
    period = max(2000, n // 50)  # about 50 steps (4 s apart at 5 kHz for 1e6 samples)
    levels = np.where((np.arange(n) // period) % 2 == 1, 8.0, 0.0)
    m = plant.simulate({"y": levels, "z": 0 * levels}, rng)
    step = tmp / "steps_long.csv"
    pd.DataFrame({"t": t, "u_y": levels, "u_z": 0 * levels, "y": m["y"], "z": m["z"]}).to_csv(step, index=False)
    return sine, step


def bench_fits(n_long: int, repeat: int = 3) -> list[dict]:
    """End-to-end fits through the CLI (best of ``repeat`` fresh processes), each against reading its recording
    with pandas."""
    import pandas as pd

    data = ROOT / "datasets" / "paper-cantilever"
    rows = []
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        sine_long, step_long = _long_recordings(tmp, n_long)
        cases = [
            ("fit-hysteresis", data / "sine_y_10V.csv.gz"),
            ("fit-hysteresis", sine_long),
            ("fit-dynamics", data / "step_y_10V.csv.gz"),
            ("fit-dynamics", step_long),
        ]
        for cmd, path in cases:
            t0 = time.perf_counter()
            n = len(pd.read_csv(path))
            read_s = time.perf_counter() - t0
            out = tmp / f"model_{cmd}_{path.stem}.json"
            secs = _time_cmd(_cli() + [cmd, str(path), "--axis", "y", "-o", str(out)], repeat=repeat)
            if not out.exists():
                raise RuntimeError(f"{cmd} {path.name} wrote no model file")
            rows.append({"name": f"{cmd} {path.name}", "samples": n, "seconds": secs,
                         "baseline": "pandas.read_csv of the same file", "baseline_seconds": read_s,
                         "ratio": secs / read_s})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="piezo-ident benchmarks")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--smoke", action="store_true", help="small sizes (CI)")
    args = ap.parse_args(argv)

    import bench_demo
    import bench_hysteresis
    import bench_loop
    import bench_play

    small = args.smoke
    result = {
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__},
        "play_bank": bench_play.run(sizes=(10_000,) if small else (100_000, 1_000_000), repeats=3 if small else 7),
        "closed_loop": bench_loop.run(sizes=(5_000,) if small else (5_000, 50_000, 500_000), repeat=2 if small else 5),
        "startup": bench_startup(repeat=2 if small else 5),
        "fits": bench_fits(20_000 if small else 1_000_000, repeat=1 if small else 3),
        "in_process": bench_in_process(ROOT / "datasets" / "paper-cantilever" / "sine_y_10V.csv.gz",
                                       repeat=1 if small else 3),
        "hysteresis_fit": {"kernel": bench_hysteresis.run_kernel(n_samples=10_000 if small else 100_000,
                                                                 repeats=3 if small else 7),
                           "cli": bench_hysteresis.run_cli(_cli(), repeat=1 if small else 3)},
        "demo": bench_demo.run(_cli(), report=not small, repeat_baseline=1 if small else 3),
    }
    result["goals"] = goals(result, result["hysteresis_fit"]["cli"]["baseline_seconds"])
    try:
        import bench_export_c

        result["c_export"] = bench_export_c.run()
    except ImportError:
        pass
    if args.json:
        print(json.dumps(result, indent=None, default=float))
    else:
        print(json.dumps(result, indent=2, default=float))
        print(f"\n{'goal':<52} {'measured':>9} {'goal':>7} {'baseline':>9} {'ratio':>7} {'goal/base':>9}")
        for g in result["goals"]:
            print(f"{g['goal']:<52} {g['seconds']:8.3f}s {g['goal_seconds']:6.2f}s {g['baseline_seconds']:8.3f}s "
                  f"{g['ratio']:6.2f}x {g['goal_ratio']:8.2f}x {'met' if g['met'] else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
