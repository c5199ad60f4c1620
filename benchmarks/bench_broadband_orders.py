"""Benchmark: broadband (time-record) fits of 4-6 mode stages at orders above 8 (issue 21), timed against a baseline.

The stages of ``tests/_broadband_stages.py`` (simulated exactly as partial fractions, independent of the fit's
code): six modes with two antiresonances (12 poles, 4 zeros, 2.4 samples of delay), and ``tests/_frf_stages.py``'s
four- and five-mode stages with their creep pole/zero pair (9 and 11 poles).  The record: 1e5 samples at
20 kHz of a random-phase multisine (every line of the period from its first up to 5 kHz, peak 1 V) played
from rest, 2 nm white sensor noise.  For each: :func:`fit_broadband` with the true orders given, and with the
orders chosen from the data.

Reported: the worst mode frequency error, K against the truth, the residual RMS over the noise (1.0 is the
floor), the in-band model error ``RMS |G/G0 - 1|`` over the excited lines up to 5 kHz against the truth
``G0``, the fit's time, and that time as a ratio to the baseline timed in the same run: one
``scipy.signal.lfilter`` pass of a 12th-order direct-form filter over the record, times the 12 + 3 evaluations
one finite-difference Jacobian of the time-domain fit needs (what a textbook output-error iteration costs).
Goals: modes within 1 %, residual near the noise, the 12-pole fit <= 3 s.  Not a test: timings vary with the
machine's load.  ``python benchmarks/bench_broadband_orders.py [--json] [--auto] [--period 5000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

N_SAMPLES = 100_000
NOISE_UM = 0.002


def _baseline_s(u: np.ndarray, repeat: int = 3) -> float:
    """One Jacobian's worth of direct-form filtering: 15 lfilter passes of a 12th-order filter over ``u``."""
    from scipy.signal import butter, lfilter

    b, a = butter(12, 0.2)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(15):
            lfilter(b, a, u)
        best = min(best, time.perf_counter() - t0)
    return best


def run(auto: bool, period: int, stages=None) -> list[dict]:
    from piezo_ident.identify.dynamics import fit_broadband
    from tests._broadband_stages import (TS, five_mode_stage, four_mode_stage, periodic_multisine, simulate,
                                         six_mode_stage)

    rows = []
    stages = stages or [six_mode_stage(), five_mode_stage(), four_mode_stage()]
    u = periodic_multisine(period, N_SAMPLES // period, 0.0, 5000.0, TS, 1)
    fit_broadband(u[:20_000], simulate(stages[0], u[:20_000], TS, NOISE_UM, 0), TS, n_zeros=0, n_poles=2)  # compile
    base = _baseline_s(u)
    for st in stages:
        y = simulate(st, u, TS, NOISE_UM, 2)
        nz, npl = len(st.dynamics.zeros), len(st.dynamics.poles)
        for label, kw in [("given", dict(n_zeros=nz, n_poles=npl))] + ([("chosen", {})] if auto else []):
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    est = fit_broadband(u, y, TS, **kw)
                except Exception as exc:        # reported, not raised: a benchmark row
                    rows.append({"stage": st.name, "orders": label, "error": str(exc)})
                    continue
            dt = time.perf_counter() - t0
            fitted = [m["frequency_hz"] for m in est.modes]
            worst = max(min(abs(f - t) for f in fitted) / t if fitted else np.inf for t in st.modes_hz())
            f = np.arange(1, period // 2) / (period * TS)
            f = f[f <= 5000.0]
            g0 = st.response(f)
            g = est.frequency_response(f)
            rows.append({"stage": st.name, "orders": label, "fitted": f"{est.orders['zeros']}/{est.orders['poles']}",
                         "true": f"{nz}/{npl}", "worst_mode_error_percent": 100 * worst,
                         "K": est.static_gain, "K_true": st.gain,
                         "residual_over_noise": est.metrics["residual_rms_um"] / NOISE_UM,
                         "in_band_error": float(np.sqrt(np.mean(np.abs(g / g0 - 1) ** 2))),
                         "fit_s": dt, "ratio_to_baseline": dt / base, "baseline_s": base,
                         "warnings": [str(w.message)[:80] for w in caught]})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--auto", action="store_true", help="also fit with the orders chosen from the data")
    ap.add_argument("--period", type=int, default=5000, help="multisine period in samples")
    args = ap.parse_args(argv)
    rows = run(args.auto, args.period)
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"1e5 samples at 20 kHz, multisine period {args.period} samples, {1e3 * NOISE_UM:g} nm noise; baseline "
          f"(15 x lfilter, 12th order) {rows[0].get('baseline_s', float('nan')):.3f} s")
    print(f"{'stage':8s} {'orders':7s} {'fit':>6s} {'true':>6s} {'worst mode %':>12s} {'K':>8s} {'K true':>7s} "
          f"{'resid/noise':>11s} {'in-band':>8s} {'s':>6s} {'/base':>6s}")
    for r in rows:
        if "error" in r:
            print(f"{r['stage']:8s} {r['orders']:7s} failed: {r['error']}")
            continue
        print(f"{r['stage']:8s} {r['orders']:7s} {r['fitted']:>6s} {r['true']:>6s} {r['worst_mode_error_percent']:12.3f} "
              f"{r['K']:8.4f} {r['K_true']:7.3f} {r['residual_over_noise']:11.3f} {r['in_band_error']:8.4f} "
              f"{r['fit_s']:6.2f} {r['ratio_to_baseline']:6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
