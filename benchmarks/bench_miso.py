"""The joint (MISO) broadband fits against a 28-state linear model fitted to the same data (issue #20).

The data: a simulated three-axis stage (``tests/_axes_plan_devices.py``: hysteresis on every path, different
dynamics per axis, six cross paths of 3-9 %, 20 nm sensor noise), random-phase multisines of 1 V on all three
inputs at once (uncorrelated: independent phases per input and per realisation, the plan's lines 2.5 Hz to
2 kHz, faded in from rest over one period, then ``--periods`` periods); ``--fit`` realisations to fit, one more
held out.

- **MISO**: per output, :func:`piezo_ident.identify.dynamics.miso.fit_miso` on the fitted realisations (every
  path into it jointly, orders from the data).
- **Baseline**: one 3-input 3-output state-space model of 28 states by subspace identification (PO-MOESP:
  the LQ factor of the block-Hankel matrices of past inputs and outputs as instruments, ``--horizon`` block
  rows; A and C from the extended observability matrix; B by linear least squares of the outputs on the
  inputs' state responses, with an initial state and an output offset per realisation).

Both predict the held-out realisation from rest (its first 0.04 s are at rest); the error is the RMS of
measured minus predicted output after removing its mean (an output offset neither model can know: the
hysteresis state at the start), over every sample.  A linear model cannot explain the hysteresis'
distortion of a 1 V multisine: both errors sit above the 20 nm noise.

``--held-out K`` holds out K realisations (default 1) and reports the RMS over them: one realisation's error
scatters by a few nm (the 28-state model's error on the six fitted ones spans 27.6-33.6 nm for x).  "fitted":
the same error on the fitted realisations.  "MISO - 28-state": per held-out realisation the difference of the
two mean square errors (the same realisation, so its own distortion largely cancels), its mean over the held-out
realisations and that mean's standard error (with two or more), nm^2.  The difference itself scatters: for
seed 3, x, over 12 held-out realisations its mean is 51 nm^2 with a standard error of 35 (about 120 nm^2 for
one realisation), so one held-out realisation cannot tell a 1 nm gap (about 60 nm^2 at 30 nm) from chance;
over 12 or more a gap of 2 standard errors stands out.

    python benchmarks/bench_miso.py [--fit 6] [--held-out 1] [--periods 4] [--seed 1] [--amplitude 1] [--linear]
        [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

N_STATES = 28


def moesp(records: list, n_states: int, horizon: int):
    """``(A, C)`` of an ``n_states`` model from ``[(U (N, m), Y (N, l))]`` by PO-MOESP (Verhaegen, 1994)."""
    blocks = []
    for u, y in records:
        m, l, i = u.shape[1], y.shape[1], horizon
        j = u.shape[0] - 2 * i + 1

        def hankel(x, start):
            return np.vstack([x[start + r:start + r + j].T for r in range(i)])

        blocks.append(np.vstack([hankel(u, i), hankel(u, 0), hankel(y, 0), hankel(y, i)]))
    h = np.hstack(blocks)
    r = np.linalg.qr(h.T, mode="r")
    low = r.T
    im, ip = i * m, i * (m + l)
    l32 = low[im + ip:, im:im + ip]
    left, s, _ = np.linalg.svd(l32, full_matrices=False)
    gamma = left[:, :n_states] * np.sqrt(s[:n_states])
    c = gamma[:l]
    a = np.linalg.lstsq(gamma[:-l], gamma[l:], rcond=None)[0]
    return a, c


def _state_regressors(a, c, u):
    """Per sample, the outputs' regressors on vec(B) (column-major), ``(N, l, n m)``, and on x0, ``(N, l, n)``."""
    n, m = a.shape[0], u.shape[1]
    s = np.zeros((n, n * m))
    p = c.copy()
    eye = np.eye(n)
    rb = np.empty((u.shape[0], c.shape[0], n * m))
    rx = np.empty((u.shape[0], c.shape[0], n))
    for k in range(u.shape[0]):
        rb[k] = c @ s
        rx[k] = p
        s = a @ s + np.kron(u[k][None, :], eye)
        p = p @ a
    return rb, rx


def fit_baseline(records, n_states: int = N_STATES, horizon: int = 24):
    """A, B, C (D = 0: the sensor reads before the new input) of the subspace model."""
    a, c = moesp(records, n_states, horizon)
    n, m, l = a.shape[0], records[0][0].shape[1], c.shape[0]
    rows, rhs, n_rec = [], [], len(records)
    for r, (u, y) in enumerate(records):
        rb, rx = _state_regressors(a, c, u)
        for o in range(l):
            x0 = np.zeros((u.shape[0], n * n_rec))
            x0[:, r * n:(r + 1) * n] = rx[:, o]
            off = np.zeros((u.shape[0], l * n_rec))
            off[:, r * l + o] = 1.0
            rows.append(np.hstack([rb[:, o], x0, off]))
            rhs.append(y[:, o])
    theta = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    b = theta[:n * m].reshape(m, n).T
    return a, b, c


def predict_baseline(model, u):
    from scipy.signal import dlsim

    a, b, c = model
    _, y, _ = dlsim((a, b, c, np.zeros((c.shape[0], b.shape[1])), 1.0), u)
    return y


def centred_rms(e) -> float:
    e = np.asarray(e) - np.mean(e)
    return float(np.sqrt(np.mean(e ** 2)))


def main(argv=None) -> int:
    from _axes_plan_devices import multisine_realisations, stage

    from piezo_ident.identify.dynamics.miso import fit_miso

    ap = argparse.ArgumentParser()
    ap.add_argument("--fit", type=int, default=6)
    ap.add_argument("--held-out", type=int, default=1,
                    help="realisations held out (the RMS over them; one realisation's error scatters by a few nm)")
    ap.add_argument("--periods", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--horizon", type=int, default=24)
    ap.add_argument("--amplitude", type=float, default=1.0, help="multisine amplitude in V")
    ap.add_argument("--linear", action="store_true",
                    help="the stage with every hysteresis replaced by its gain (a linear device)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    dev = stage()
    if args.linear:
        from dataclasses import replace

        from piezo_ident.models.hysteresis import PIModel

        dev = replace(dev, paths={k: replace(p, hysteresis=PIModel(radii=[0.0], weights=[p.hysteresis.weights.sum()]))
                                  for k, p in dev.paths.items()})
    axes = dev.axes
    recs = multisine_realisations(dev, args.fit + args.held_out, seed=args.seed, periods=args.periods,
                                  amplitude_v=args.amplitude)
    fit_recs, held = recs[:args.fit], recs[args.fit:]
    out = {"outputs": {}, "n_states_baseline": N_STATES, "realisations_fitted": args.fit,
           "samples_per_realisation": int(held[0][0][axes[0]].size)}
    t0 = time.perf_counter()
    model = fit_baseline([(np.column_stack([u[a] for a in axes]), np.column_stack([m[a] for a in axes]))
                          for u, m in fit_recs], N_STATES, args.horizon)
    out["baseline_fit_s"] = time.perf_counter() - t0
    out["baseline_stable"] = bool(np.max(np.abs(np.linalg.eigvals(model[0]))) < 1.0)
    y_base = [predict_baseline(model, np.column_stack([u[a] for a in axes])) for u, _ in held]
    miso_s = 0.0
    steady = 200 + int(round(0.4 / dev.sample_time_s))      # after the rest and the fade-in period
    for k, o in enumerate(axes):
        t0 = time.perf_counter()
        fit = fit_miso([(u, m[o]) for u, m in fit_recs], o, dev.sample_time_s)
        miso_s += time.perf_counter() - t0
        states = sum(e.orders["poles"] for e in fit.paths.values())
        e_miso = [m[o] - fit.predict(u) for u, m in held]
        e_base = [m[o] - yb[:, k] for (_, m), yb in zip(held, y_base)]
        rms = lambda es, first=0: float(np.sqrt(np.mean([centred_rms(e[first:]) ** 2 for e in es])))
        train_miso = [m[o] - fit.predict(u) for u, m in fit_recs]
        train_base = [m[o] - predict_baseline(model, np.column_stack([u[a] for a in axes]))[:, k] for u, m in fit_recs]
        diff = np.array([1e6 * (centred_rms(a) ** 2 - centred_rms(b) ** 2) for a, b in zip(e_miso, e_base)])
        diff_se = float(np.std(diff, ddof=1) / np.sqrt(diff.size)) if diff.size > 1 else None
        out["outputs"][o] = {"miso_rms_nm": 1e3 * rms(e_miso), "baseline_rms_nm": 1e3 * rms(e_base),
                             "miso_minus_baseline_mse_nm2": float(diff.mean()),
                             "miso_minus_baseline_mse_se_nm2": diff_se,
                             "miso_steady_rms_nm": 1e3 * rms(e_miso, steady),
                             "baseline_steady_rms_nm": 1e3 * rms(e_base, steady),
                             "miso_fitted_rms_nm": 1e3 * rms(train_miso), "baseline_fitted_rms_nm": 1e3 * rms(train_base),
                             "miso_poles": {a: e.orders["poles"] for a, e in fit.paths.items()},
                             "miso_states": states, "noise_nm": 1e3 * dev.noise_std_um[o]}
    out["miso_fit_s"] = miso_s
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.held_out} held-out realisation(s), RMS error after removing its mean (nm); {args.fit} realisations "
              f"fitted, {out['samples_per_realisation']} samples each; 'fitted': the same on the fitted realisations")
        print(f"{'output':8s} {'MISO':>8s} {'28-state':>9s} {'MISO':>8s} {'28-state':>9s} {'MISO':>8s} {'28-state':>9s} "
              f"{'noise':>6s} {'MISO - 28-state':>17s}  MISO poles per path")
        print(f"{'':8s} {'all samples':>18s} {'steady periods':>18s} {'fitted':>18s} {'':6s} {'MSE nm^2 (s.e.)':>17s}")
        for o, r in out["outputs"].items():
            se = r["miso_minus_baseline_mse_se_nm2"]
            gap = f"{r['miso_minus_baseline_mse_nm2']:7.0f}" + (f" ({se:5.0f})" if se is not None else " " * 8)
            print(f"{o:8s} {r['miso_rms_nm']:8.2f} {r['baseline_rms_nm']:9.2f} {r['miso_steady_rms_nm']:8.2f} "
                  f"{r['baseline_steady_rms_nm']:9.2f} {r['miso_fitted_rms_nm']:8.2f} {r['baseline_fitted_rms_nm']:9.2f} "
                  f"{r['noise_nm']:6.1f} {gap:>17s}  {r['miso_poles']}")
        print(f"fit time: MISO {miso_s:.1f} s (3 outputs), 28-state subspace {out['baseline_fit_s']:.1f} s "
              f"(stable: {out['baseline_stable']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
