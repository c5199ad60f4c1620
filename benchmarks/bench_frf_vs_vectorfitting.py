"""Benchmark: the frequency-response fit against scikit-rf's ``VectorFitting`` on simulated stages.

The stages of ``tests/_frf_stages.py``: 2 to 6 modes, a creep pole/zero pair below 10 Hz lifting the gain by
10-20 %, a delay of 60-230 µs, 4000 log-spaced points from 1 Hz to 5 kHz with 2 % relative complex noise.
For each: our fit with the orders chosen from the data, then scikit-rf's vector fitting with the same number
of poles (as real + complex starting poles, log-spaced, constant term, no DC enforcement: the data have no
0 Hz point; it has no delay term, so it spends poles on the delay as any rational fit must), and once more
on the data with the true delay taken out (the most generous comparison: VF given the delay we estimate).

Reported per stage: in-band error (RMS of ``|G/H - 1|`` over all points) of ours, of VectorFitting and of the
truth itself (the noise floor), the worst mode frequency error, K against the truth, the time of each.
Goals (issue 21): ours within 1.2x the noise floor, every mode within 1 %, lower than VectorFitting on every
stage, <= 3 s for 4000 points.  scikit-rf is a benchmark-only dependency (``pip install scikit-rf``); without it
only our side runs.  Timings vary with the machine's load: each fit's CPU time (``time.process_time``) is
reported beside its wall time.

``--sampled TS`` adds the same stages measured on the sampled rig (ZOH input, sensor read before the input,
sample time ``TS``; 4000 points from 1 Hz to 98 % of Nyquist, computed exactly from the sampled state space),
fitted with ``sampled=True``: the errors against the truth's, the modes, K, the CPU time (scikit-rf has no
model of the ZOH, so it is not run there).  ``python benchmarks/bench_frf_vs_vectorfitting.py [--json]
[--noise 0.02] [--seed 1] [--sampled 5e-5]``.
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


def skrf_fit(f_hz: np.ndarray, h: np.ndarray, n_poles: int):
    """scikit-rf's vector fit with ``n_poles`` poles: ``(response at f_hz, seconds)`` or None without skrf."""
    try:
        import skrf
        from skrf.vectorFitting import VectorFitting
    except ImportError:
        return None
    net = skrf.Network(frequency=skrf.Frequency.from_f(f_hz, unit="hz"), s=h.reshape(-1, 1, 1))
    vfit = VectorFitting(net)
    n_cmplx, n_real = n_poles // 2, n_poles % 2
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        vfit.vector_fit(n_poles_real=n_real, n_poles_cmplx=n_cmplx, init_pole_spacing="log", parameter_type="s",
                        fit_constant=True, enforce_dc=False)
    dt = time.perf_counter() - t
    return vfit.get_model_response(0, 0, freqs=f_hz), dt


def run(noise: float, seed: int) -> list[dict]:
    from piezo_ident.identify.dynamics import fit_frequency_response
    from tests._frf_stages import in_band_error, matched_mode_errors, measure, stages

    rows = []
    fit_frequency_response(*measure(stages()[0], noise, seed, n_points=400)[::2])     # compile the kernels
    for st in stages():
        f, g0, h = measure(st, noise, seed)
        t, c = time.perf_counter(), time.process_time()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            est = fit_frequency_response(f, h)
        ours_s, ours_cpu_s = time.perf_counter() - t, time.process_time() - c
        floor = in_band_error(g0, h)
        ours = in_band_error(est.frequency_response(f), h)
        n_p = est.orders["poles"]
        row = {"stage": st.name, "points": int(f.size), "orders": est.orders, "noise_floor": floor,
               "ours_error": ours, "ours_over_floor": ours / floor,
               "worst_mode_error_percent": 100 * max(matched_mode_errors(est, st)),
               "K": est.static_gain, "K_true": float(st.gain * st.dynamics(np.array([0j]))[0].real),
               "delay_us": 1e6 * est.delay_s, "delay_true_us": 1e6 * st.delay_s, "ours_s": ours_s,
               "ours_cpu_s": ours_cpu_s, "warnings": [str(w.message) for w in caught]}
        other = skrf_fit(f, h, n_p)
        if other is not None:
            g_vf, vf_s = other
            row.update(vectfit_error=in_band_error(g_vf, h), vectfit_s=vf_s)
            # the most generous comparison: the true delay taken out of the data before its fit, put back after
            turn = np.exp(2j * np.pi * f * st.delay_s)
            g_vd, _ = skrf_fit(f, h * turn, n_p)
            row.update(vectfit_true_delay_error=in_band_error(g_vd / turn, h))
        rows.append(row)
    return rows


def run_sampled(noise: float, seed: int, sample_time_s: float) -> list[dict]:
    """The stages measured on the sampled rig, fitted with ``sampled=True`` (module docstring)."""
    from piezo_ident.identify.dynamics import fit_frequency_response
    from piezo_ident.identify.dynamics.frf_sampled import SampledModel
    from piezo_ident.identify.dynamics.rational import RationalForm
    from tests._frf_stages import in_band_error, matched_mode_errors, measure_sampled, stages

    rows = []
    for st in stages():
        f, g0, h = measure_sampled(st, noise, seed, sample_time_s)
        t, c = time.perf_counter(), time.process_time()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            est = fit_frequency_response(f, h, sample_time_s=sample_time_s, sampled=True)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        form, theta = RationalForm.from_roots(est.dynamics.zeros, est.dynamics.poles, 2 * np.pi * 300.0)
        g = SampledModel(2 * np.pi * f, sample_time_s).response(form, theta, est.static_gain, est.delay_s)
        floor = in_band_error(g0, h)
        rows.append({"stage": st.name, "sample_time_s": sample_time_s, "points": int(f.size), "orders": est.orders,
                     "true_orders": {"zeros": len(st.dynamics.zeros), "poles": len(st.dynamics.poles)},
                     "noise_floor": floor, "ours_error": in_band_error(g, h),
                     "ours_over_floor": in_band_error(g, h) / floor,
                     "worst_mode_error_percent": 100 * max(matched_mode_errors(est, st)),
                     "K": est.static_gain, "K_true": float(st.gain * st.dynamics(np.array([0j]))[0].real),
                     "delay_us": 1e6 * est.delay_s, "delay_true_us": 1e6 * st.delay_s, "ours_s": wall,
                     "ours_cpu_s": cpu, "warnings": [str(w.message) for w in caught]})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", type=float, default=0.02)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--sampled", type=float, default=None, metavar="TS",
                    help="also the stages measured on a rig sampling every TS seconds, fitted with sampled=True")
    args = ap.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows = run(args.noise, args.seed)
    sampled = [] if args.sampled is None else run_sampled(args.noise, args.seed, args.sampled)
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    if args.json:
        print(json.dumps({"load_average": [load, load_after], "continuous": rows, "sampled": sampled}, indent=1))
        return 0
    print(f"load average {load:.1f} before, {load_after:.1f} after")
    print(f"{'stage':8} {'z/p':>6} {'floor %':>8} {'ours %':>7} {'/floor':>7} {'VF %':>7} {'mode %':>7} "
          f"{'VF-d %':>7} {'K':>7} {'K true':>7} {'delay':>6} {'true':>6} {'ours s':>7} {'cpu s':>6} {'VF s':>6}")
    for r in rows:
        print(f"{r['stage']:8} {r['orders']['zeros']:>2}/{r['orders']['poles']:<3} {100 * r['noise_floor']:8.3f} "
              f"{100 * r['ours_error']:7.3f} {r['ours_over_floor']:7.3f} "
              f"{100 * r.get('vectfit_error', np.nan):7.3f} {r['worst_mode_error_percent']:7.3f} "
              f"{100 * r.get('vectfit_true_delay_error', np.nan):7.3f} {r['K']:7.4f} "
              f"{r['K_true']:7.4f} {r['delay_us']:6.1f} {r['delay_true_us']:6.1f} {r['ours_s']:7.2f} "
              f"{r['ours_cpu_s']:6.2f} {r.get('vectfit_s', np.nan):6.2f}")
    if sampled:
        print(f"sampled rig, T = {args.sampled:g} s:")
        print(f"{'stage':8} {'z/p':>6} {'true':>6} {'floor %':>8} {'ours %':>7} {'/floor':>7} {'mode %':>7} "
              f"{'K':>7} {'K true':>7} {'delay':>6} {'true':>6} {'wall s':>7} {'cpu s':>6}")
    for r in sampled:
        print(f"{r['stage']:8} {r['orders']['zeros']:>2}/{r['orders']['poles']:<3} "
              f"{r['true_orders']['zeros']:>2}/{r['true_orders']['poles']:<3} {100 * r['noise_floor']:8.3f} "
              f"{100 * r['ours_error']:7.3f} {r['ours_over_floor']:7.3f} {r['worst_mode_error_percent']:7.3f} "
              f"{r['K']:7.4f} {r['K_true']:7.4f} {r['delay_us']:6.1f} {r['delay_true_us']:6.1f} {r['ours_s']:7.2f} "
              f"{r['ours_cpu_s']:6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
