"""Benchmark: the dynamics fits' numerics, library calls against the hand-written ones, whole commands.

Issue 19's rule: a hand-written optimiser or factorisation stays only where it makes the *whole command*
at least 2x faster than the library call.  Each command runs in a fresh interpreter, once with the
package as it is (``scipy.optimize.least_squares``, ``numpy.linalg.lstsq``, ``scipy.linalg.qr``) and once
with the hand-written Householder least squares and staircase QR put back (the Levenberg-Marquardt is the package's on both sides)
(``handwritten_numerics.install``), alternately, best of ``repeat`` each; the ratio is hand-written time
over library time (above 1: the library is faster).  The fitted poles, zeros, gain and delay of the two
are compared too (the largest difference, relative and in the fit's own standard deviations).

Commands: ``fit-dynamics`` on the resonant stage's PRBS record and frequency response (the optimiser and
the linear least squares of the broadband and FRF fits), on the cantilever's step train and single step
(the step fit's R factor), and ``fit-all`` of the cantilever's recorded plan (all of them together).

Run ``python benchmarks/bench_numerics.py`` (``--smoke``: the two cheapest commands, one run each;
``--json`` for one JSON object).  Not a test: timings vary with the machine's load.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DATA = ROOT / "datasets"

#: (name, arguments after ``piezo-ident``, the model file's axis to compare); ``{out}`` is the output file
COMMANDS = [
    ("fit-dynamics step_y_10V (one step)",
     ["fit-dynamics", str(DATA / "paper-cantilever" / "step_y_10V.csv.gz"), "--axis", "y", "-o", "{out}"]),
    ("fit-dynamics frf_y (FRF, 250 points)",
     ["fit-dynamics", str(DATA / "resonant-stage" / "frf_y.csv"), "--axis", "y", "--sample-time", "1e-4",
      "-o", "{out}"]),
    ("fit-dynamics broadband_y (PRBS record)",
     ["fit-dynamics", str(DATA / "resonant-stage" / "broadband_y.csv.gz"), "--axis", "y", "-o", "{out}"]),
    ("fit-dynamics steps_y (step train)",
     ["fit-dynamics", str(DATA / "paper-cantilever" / "steps_y.csv.gz"), "--axis", "y", "-o", "{out}"]),
    ("fit-all paper-cantilever (recorded plan)",
     ["fit-all", str(DATA / "paper-cantilever"), "-o", "{out}"]),
]

_RUNNER = """
import sys
sys.path.insert(0, {here!r})
from piezo_ident.cli.main import main          # first: it sets the BLAS threads before numpy is imported
if {handwritten!r}:
    import handwritten_numerics
    handwritten_numerics.install()
main(args={args!r}, prog_name="piezo-ident")
"""


def _run(args: list[str], handwritten: bool) -> tuple[float, float]:
    """Wall and CPU seconds (user + system, every thread) of one command in a fresh interpreter."""
    import resource

    code = _RUNNER.format(here=str(HERE), handwritten=handwritten, args=args)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    dt = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"piezo-ident {' '.join(args)} failed ({proc.returncode}): {proc.stderr.strip()[-800:]}")
    return dt, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _fitted(path: Path) -> dict:
    """Every axis's dynamics section of MODEL.json (and of its coupling paths), by path name."""
    doc = json.loads(path.read_text())
    out = {}
    for ax, sec in doc.get("axes", {}).items():
        if sec.get("dynamics"):
            out[ax] = sec["dynamics"]
        for src, path_sec in (sec.get("coupling") or {}).items():
            if isinstance(path_sec, dict) and path_sec.get("dynamics"):
                out[f"{src}->{ax}"] = path_sec["dynamics"]
    return out


def _largest_difference(a: dict, b: dict) -> dict:
    """The largest difference of the poles, zeros, static gain and delay between two models: relative, and in
    the standard deviations the second model gives them (``in_std``)."""
    worst = {"relative": 0.0, "in_std": 0.0}

    def note(va, vb, std):
        worst["relative"] = max(worst["relative"], abs(va - vb) / max(abs(vb), 1e-300))
        if std and std > 0:
            worst["in_std"] = max(worst["in_std"], abs(va - vb) / std)

    for name, db in b.items():
        da = a.get(name)
        if da is None:
            worst["relative"] = worst["in_std"] = np.inf
            continue
        unc = db.get("uncertainty") or {}
        for key in ("poles", "zeros"):
            ra = np.array([complex(*p) for p in da.get(key, [])])
            rb = np.array([complex(*p) for p in db.get(key, [])])
            if ra.size != rb.size:
                worst["relative"] = worst["in_std"] = np.inf
                continue
            stds = unc.get(key + "_std") or [[0.0, 0.0]] * rb.size
            ia, ib = np.lexsort((ra.imag, ra.real)), np.lexsort((rb.imag, rb.real))
            for i, j in zip(ia, ib):
                note(ra[i].real, rb[j].real, stds[j][0] if abs(rb[j].real) > 0 else None)
                if rb[j].imag:
                    note(ra[i].imag, rb[j].imag, stds[j][1])
        note(da.get("static_gain", 0.0), db.get("static_gain", 0.0), db.get("static_gain_std"))
        if db.get("delay_s"):
            note(da.get("delay_s", 0.0), db["delay_s"], db.get("delay_std_s"))
    return worst


def run(smoke: bool = False, repeat: int = 3) -> list[dict]:
    """Each command with the library numerics and with the hand-written ones (see the module docstring).

    Returns
    -------
    list of dict
        ``name``, ``library_seconds``, ``handwritten_seconds`` (best of ``repeat``), ``ratio``
        (hand-written over library), the same of CPU seconds (``library_cpu_seconds``, ...,
        ``cpu_ratio``: steadier on a loaded machine), ``keep_handwritten`` (both ratios below 1/2), ``difference`` (the largest
        difference of the fitted roots, gain and delay: relative, and in the fit's standard deviations).
    """
    commands = COMMANDS[:2] if smoke else COMMANDS
    repeat = 1 if smoke else repeat
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_numerics_") as tmpd:
        tmp = Path(tmpd)
        for handwritten in (False, True):             # compile / load every kernel once, untimed
            _run([a.replace("{out}", str(tmp / "warm.json")) for a in COMMANDS[0][1]], handwritten)
            _run([a.replace("{out}", str(tmp / "warm.json")) for a in COMMANDS[1][1]], handwritten)
        for name, args in commands:
            best = {False: np.inf, True: np.inf}
            cpu = dict(best)
            outs = {}
            for _ in range(repeat):
                for handwritten in (False, True):
                    out = tmp / f"{'hand' if handwritten else 'lib'}.json"
                    out.unlink(missing_ok=True)
                    wall, used = _run([a.replace("{out}", str(out)) for a in args], handwritten)
                    best[handwritten], cpu[handwritten] = min(best[handwritten], wall), min(cpu[handwritten], used)
                    outs[handwritten] = _fitted(out)
            ratio, cpu_ratio = best[True] / best[False], cpu[True] / cpu[False]
            rows.append({"name": name, "library_seconds": best[False], "handwritten_seconds": best[True],
                         "ratio": ratio, "library_cpu_seconds": cpu[False], "handwritten_cpu_seconds": cpu[True],
                         "cpu_ratio": cpu_ratio, "keep_handwritten": bool(ratio < 0.5 and cpu_ratio < 0.5),
                         "difference": _largest_difference(outs[False], outs[True])})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rows = run(args.smoke, args.repeat)
    if args.json:
        print(json.dumps({"numerics": rows}, indent=1))
        return 0
    print(f"{'command':<44} {'library':>8} {'hand':>8} {'hand/lib':>9} {'CPU lib':>8} {'hand':>8} {'hand/lib':>9}"
          "  largest difference")
    for r in rows:
        d = r["difference"]
        print(f"{r['name']:<44} {r['library_seconds']:7.2f}s {r['handwritten_seconds']:7.2f}s {r['ratio']:9.2f} "
              f"{r['library_cpu_seconds']:7.2f}s {r['handwritten_cpu_seconds']:7.2f}s {r['cpu_ratio']:9.2f}  "
              f"{d['relative']:.1e} relative, {d['in_std']:.2f} std")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
