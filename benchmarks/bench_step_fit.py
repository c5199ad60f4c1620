"""Benchmark: the step fit's order search with Levenberg-Marquardt on n + 1 rows, against all the fitted rows.

The cases are ``fit-all``'s four step fits of the embedded plan (``steps_y``/``steps_z``: the direct paths and
the couplings, 18 500 samples each, orders and delay chosen) and ``fit-dynamics`` of one 10 V step
(``step_y_10V``, 1000 samples).  The baseline, timed in the same run on the same data, is the same search
with ``scipy.optimize.least_squares`` given the residual and Jacobian on every fitted row (what the fit did
before :mod:`piezo_ident.identify.dynamics.compressed`); the chosen orders must agree.  CPU seconds
(``time.process_time``), best of ``repeat``.  Not a test: timings vary with the machine's load.
Run ``python benchmarks/bench_step_fit.py`` (``--smoke`` for the single step only, ``--json`` for one JSON
object).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


class _AllRows:
    """The baseline: ``refine`` given the residual and Jacobian on every fitted row."""

    def __init__(self, prob, lay):
        self.prob, self.lay = prob, lay

    def residual(self, theta):
        return self.prob.residual(theta, self.lay)

    def jacobian(self, theta):
        return self.prob.jacobian(theta, self.lay)


def _cases(smoke: bool) -> list[tuple[str, Path, str, str | None]]:
    data = ROOT / "datasets" / "paper-cantilever"
    cases = [("fit-dynamics step_y_10V", data / "step_y_10V.csv.gz", "y", None)]
    if not smoke:
        cases += [(f"fit-all {f} U_{i or o} -> {o}", data / f"{f}.csv.gz", o, i)
                  for f, o, i in (("steps_y", "y", None), ("steps_y", "z", "y"), ("steps_z", "z", None),
                                  ("steps_z", "y", "z"))]
    return cases


def _fit(path: Path, axis: str, from_axis: str | None):
    from piezo_ident.identify.dynamics import fit_axis_dynamics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_axis_dynamics(path, axis, from_axis=from_axis, kind="step")


def _cpu(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def run(smoke: bool = False, repeat: int = 2) -> list[dict]:
    import piezo_ident.identify.dynamics.refine as refine

    compressed = refine.CompressedProblem
    cases = _cases(smoke)
    _fit(*cases[0][1:])                              # load the compiled kernels once
    rows = []
    for name, path, axis, from_axis in cases:
        ours, fit = _cpu(lambda: _fit(path, axis, from_axis), repeat)
        refine.CompressedProblem = _AllRows
        try:
            base, fit_base = _cpu(lambda: _fit(path, axis, from_axis), repeat)
        finally:
            refine.CompressedProblem = compressed
        orders, orders_base = fit.section["orders"], fit_base.section["orders"]
        if orders != orders_base:
            raise RuntimeError(f"{name}: orders {orders} on n + 1 rows, {orders_base} on all rows")
        rows.append({"name": name, "orders": [orders["zeros"], orders["poles"]], "cpu_seconds": ours,
                     "baseline": "the same search, least_squares on all fitted rows", "baseline_cpu_seconds": base,
                     "ratio": ours / base})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="the single step only")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    rows = run(smoke=args.smoke, repeat=1 if args.smoke else 2)
    if args.json:
        print(json.dumps({"step_fit": rows}, indent=1))
        return 0
    total, total_base = sum(r["cpu_seconds"] for r in rows), sum(r["baseline_cpu_seconds"] for r in rows)
    for r in rows:
        print(f"{r['name']:<34} orders {r['orders'][0]}/{r['orders'][1]}  {r['cpu_seconds']:6.2f} s CPU  "
              f"all rows {r['baseline_cpu_seconds']:6.2f} s  ratio {r['ratio']:.2f}")
    print(f"{'total':<47} {total:6.2f} s CPU  all rows {total_base:6.2f} s  ratio {total / total_base:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
