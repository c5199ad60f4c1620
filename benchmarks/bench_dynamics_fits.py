"""Benchmark: the frequency-response and broadband dynamics fits, against baselines timed in the same run.

- broadband: a 1e5-sample PRBS record of a 6-pole stage (three modes, 3 samples of delay, 20 nm noise),
  fitted with the orders given (0 zeros, 6 poles) and with the orders chosen from the data; baselines:
  one ``scipy.signal.lsim`` of the continuous model over the record, and one ``numpy.fft.rfft`` of it.
- frequency response: 300 log-spaced points of the two-mode stage with a delay and 3 % noise, orders
  given (0/5) and chosen; baseline: one ``scipy.signal.freqs`` of the model on the same points.

Goals: broadband 6-pole fit of 1e5 samples <= 2 s, frequency-response fit of 300 points <= 0.5 s (orders
given).  Not a test: timings vary with the machine's load.  Run ``python benchmarks/bench_dynamics_fits.py``
(``--smoke`` for small sizes, ``--json`` for one JSON object).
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


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _six_pole_stage():
    from piezo_ident.models.dynamics import Dynamics
    from tests._dyn_plants import mode

    return Dynamics(zeros=[], poles=mode(400.0, 0.03) + mode(1200.0, 0.05) + mode(2500.0, 0.02))


def bench_broadband(n: int = 100_000, repeat: int = 2) -> list[dict]:
    from scipy.signal import lsim

    from piezo_ident.identify.dynamics import fit_broadband
    from tests._dyn_plants import TS, prbs, record

    dyn = _six_pole_stage()
    u, y = record(dyn, 1.5, 3, prbs(n, seed=1), 0.02, seed=2, offset_um=0.1, before_v=prbs(2000, seed=3))
    t = np.arange(n) * TS
    sys_c = (1.5 * dyn.num, dyn.den)
    t_lsim = _best(lambda: lsim(sys_c, u, t), repeat)
    t_fft = _best(lambda: np.fft.rfft(y), 5)
    fit_broadband(u[:5000], y[:5000], TS, n_zeros=0, n_poles=2)          # compile / load the kernels once
    rows = []
    for label, kw in (("orders given (0/6)", dict(n_zeros=0, n_poles=6)), ("orders chosen", {})):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            est = fit_broadband(u, y, TS, **kw)
            secs = _best(lambda: fit_broadband(u, y, TS, **kw), repeat if kw else 1)
        rows.append({"name": f"broadband {n} samples, {label}", "seconds": secs, "lsim_seconds": t_lsim,
                     "ratio_lsim": secs / t_lsim, "fft_seconds": t_fft, "ratio_fft": secs / t_fft,
                     "orders": est.orders, "goal_seconds": 2.0 if kw else None})
    return rows


def bench_frequency(points: int = 300, repeat: int = 3) -> list[dict]:
    from scipy.signal import freqs

    from piezo_ident.identify.dynamics import fit_frequency_response
    from tests._dyn_plants import TS, noisy_frf, two_mode_stage

    dyn = two_mode_stage()
    f = np.geomspace(5.0, 5000.0, points)
    _, h = noisy_frf(dyn, 1.5, 3 * TS, f, 0.03, seed=1)
    t_freqs = _best(lambda: freqs(dyn.num, dyn.den, worN=2 * np.pi * f), 20)
    fit_frequency_response(f, h, n_zeros=0, n_poles=2)
    rows = []
    for label, kw in (("orders given (0/5)", dict(n_zeros=0, n_poles=5)), ("orders chosen", {})):
        est = fit_frequency_response(f, h, **kw)
        secs = _best(lambda: fit_frequency_response(f, h, **kw), repeat)
        rows.append({"name": f"frequency response {points} points, {label}", "seconds": secs,
                     "freqs_seconds": t_freqs, "ratio_freqs": secs / t_freqs, "orders": est.orders,
                     "goal_seconds": 0.5 if kw else None})
    return rows


def run(smoke: bool = False) -> dict:
    return {"broadband": bench_broadband(20_000 if smoke else 100_000, 1 if smoke else 2),
            "frequency_response": bench_frequency(100 if smoke else 300, 1 if smoke else 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = run(args.smoke)
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    for group in res.values():
        for row in group:
            base = {k: v for k, v in row.items() if k.startswith("ratio")}
            goal = f"  (goal <= {row['goal_seconds']} s)" if row["goal_seconds"] else ""
            print(f"{row['name']:<52} {row['seconds']:7.3f} s  " + "  ".join(f"{k} {v:,.0f}x" for k, v in base.items())
                  + f"  orders {row['orders']['zeros']}/{row['orders']['poles']}{goal}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
