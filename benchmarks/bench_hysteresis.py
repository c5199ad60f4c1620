"""Benchmark: the hysteresis fit, its compiled play bank and ``fit-hysteresis`` end to end.

- The fit's play bank (states and their derivatives wrt the radii and the initial state, through the
  sampled D(s), at every 20th sample) against a plain C loop compiled in the same run: one operator at
  a time, the filter in direct form with its states in registers (what the fit's kernel did before
  issue #10), on the very same arrays; for D(s) of 2 poles (the paper's D_y) and of 6 (with a mode at
  zeta 0.02, which the fit refused before issue #12).
- ``fit-hysteresis`` on the embedded ``sine_y_10V`` with the dynamics in MODEL.json and ``--validate
  sine_y_5V``, as the demo runs it, fresh process (wall and CPU seconds), against a fresh process that only
  imports what the fit needs (numpy, numba and its compiled-code cache, pandas, scipy.optimize; cvxpy only
  when a constraint on the weights binds, which it does not on this recording): the floor no fit can go below.

Run ``python benchmarks/bench_hysteresis.py`` (prints a table) or call :func:`run_kernel` / :func:`run_cli`.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_play import _best_of, _ptr  # the same timing and pointer helpers as the play-bank benchmark

ROOT = Path(__file__).resolve().parents[1]

C_SOURCE = r"""
#include <stddef.h>
void fit_bank(const double *u, size_t n_samples, const double *radii, size_t n_ops, const double *p0,
              const double *dr0, const double *dq0, const double *b, const double *a, const double *zi,
              size_t m, const long *rows, size_t n_rows, double *phi, double *d_r, double *d_q)
{
    double zp[32], zr[32], zq[32];
    for (size_t i = 0; i < n_ops; ++i) {
        double s = p0[i], sr = dr0[i], sq = dq0[i];
        const double r = radii[i];
        for (size_t j = 0; j < m; ++j) { zp[j] = zi[j] * s; zr[j] = zi[j] * sr; zq[j] = zi[j] * sq; }
        size_t nxt = 0;
        for (size_t k = 0; k < n_samples && nxt < n_rows; ++k) {
            const double lo = u[k] - r, hi = u[k] + r;
            if (s < lo) { s = lo; sr = -1.0; sq = 0.0; } else if (s > hi) { s = hi; sr = 1.0; sq = 0.0; }
            double yp = s, yr = sr, yq = sq;
            if (m > 0) {
                yp = b[0] * s + zp[0]; yr = b[0] * sr + zr[0]; yq = b[0] * sq + zq[0];
                for (size_t j = 0; j + 1 < m; ++j) {
                    zp[j] = b[j + 1] * s + zp[j + 1] - a[j + 1] * yp;
                    zr[j] = b[j + 1] * sr + zr[j + 1] - a[j + 1] * yr;
                    zq[j] = b[j + 1] * sq + zq[j + 1] - a[j + 1] * yq;
                }
                zp[m - 1] = b[m] * s - a[m] * yp; zr[m - 1] = b[m] * sr - a[m] * yr; zq[m - 1] = b[m] * sq - a[m] * yq;
                for (size_t j = 0; j < m; ++j) {      /* no subnormal numbers (about 100x slower) */
                    if (zq[j] < 1e-150 && zq[j] > -1e-150) zq[j] = 0.0;
                    if (zp[j] < 1e-150 && zp[j] > -1e-150) zp[j] = 0.0;
                }
            }
            if ((size_t)rows[nxt] == k) {
                phi[nxt * n_ops + i] = yp; d_r[nxt * n_ops + i] = yr; d_q[nxt * n_ops + i] = yq;
                ++nxt;
            }
        }
    }
}
"""


def _compile(workdir: Path) -> ctypes.CDLL:
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    src, lib = workdir / "fit_bank.c", workdir / "libfit_bank.so"
    src.write_text(C_SOURCE)
    subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(src)], check=True,
                   capture_output=True, text=True)
    dll = ctypes.CDLL(str(lib))
    dbl, size = ctypes.POINTER(ctypes.c_double), ctypes.c_size_t
    dll.fit_bank.argtypes = [dbl, size, dbl, size, dbl, dbl, dbl, dbl, dbl, dbl, size,
                             ctypes.POINTER(ctypes.c_long), size, dbl, dbl, dbl]
    dll.fit_bank.restype = None
    return dll


def _six_poles():
    from piezo_ident.models.dynamics import Dynamics

    def mode(f_hz, zeta):
        w = 2 * np.pi * f_hz
        return complex(-zeta * w, w * np.sqrt(1 - zeta ** 2))

    light, damped = mode(600.0, 0.02), mode(1500.0, 0.3)
    return Dynamics(zeros=[-7461.0, 3601.0],
                    poles=[-172.0, -2333.0, light, light.conjugate(), damped, damped.conjugate()])


def run_kernel(n_samples: int = 100_000, n_operators: int = 15, repeats: int = 7) -> list[dict]:
    """Time the fit's play bank with derivatives against the C loop, for a 2-pole and a 6-pole D(s).

    Returns
    -------
    list of dict
        One row per D(s): ``poles``, ``n_samples``, ``n_operators``, ``c_s``, ``numba_s`` (the
        kernel, parallel over operator chunks), ``numba_1thread_s``, ``numba_over_c``,
        ``numba_1thread_over_c`` and ``max_abs_diff`` of the regressors (the C loop filters in
        direct form, the kernel in second-order sections: they agree to rounding).
    """
    import numba
    from scipy.signal import lfilter_zi

    from piezo_ident.identify.hysteresis.bank import fit_bank, initial_state, sensor_filter
    from piezo_ident.models.dynamics import paper_dynamics

    ts = 2e-4
    u = 10.0 * np.sin(2 * np.pi * 0.1 * np.arange(n_samples) * ts)
    radii = np.linspace(0.0, 9.0, n_operators)
    z0, dr0, dq0 = initial_state(float(u[0]), radii, float(u[0]) + 3.0)
    rows = np.arange(0, n_samples, 20, dtype=np.int64)
    out = []
    with tempfile.TemporaryDirectory(prefix="bench_hysteresis_") as tmp:
        dll = _compile(Path(tmp))
        for dyn in (paper_dynamics()["y"], _six_poles()):
            b, a = dyn.sensor_tf(ts)
            m = max(b.size, a.size)
            b, a = np.pad(b, (0, m - b.size)), np.pad(a, (0, m - a.size))
            zi = np.ascontiguousarray(lfilter_zi(b, a))
            filt = sensor_filter(dyn, ts)
            res = {key: np.empty((rows.size, n_operators)) for key in ("phi", "dr", "dq", "phi_c", "dr_c", "dq_c")}
            rows_c = rows.astype(np.int_)
            call_c = lambda: dll.fit_bank(_ptr(u), u.size, _ptr(radii), n_operators, _ptr(z0), _ptr(dr0),
                                          _ptr(dq0), _ptr(b), _ptr(a), _ptr(zi), m - 1,
                                          rows_c.ctypes.data_as(ctypes.POINTER(ctypes.c_long)), rows.size,
                                          _ptr(res["phi_c"]), _ptr(res["dr_c"]), _ptr(res["dq_c"]))

            def call_nb(threads):
                return lambda: fit_bank(u, radii, z0, dr0, dq0, filt.sos, filt.zi, rows, res["phi"], res["dr"],
                                        res["dq"], threads)

            call_c()
            call_nb(1)()                   # compile / load from cache outside the timing
            c_s = _best_of(call_c, repeats)
            nb_s = _best_of(call_nb(numba.get_num_threads()), repeats)
            nb1_s = _best_of(call_nb(1), repeats)
            diff = max(float(np.max(np.abs(res[k] - res[k + "_c"]))) for k in ("phi", "dr", "dq"))
            out.append({"poles": int(dyn.poles.size), "n_samples": int(n_samples), "n_operators": int(n_operators),
                        "c_s": c_s, "numba_s": nb_s, "numba_1thread_s": nb1_s, "numba_over_c": nb_s / c_s,
                        "numba_1thread_over_c": nb1_s / c_s, "max_abs_diff": diff})
    return out


def _time_process(cmd: list[str], repeat: int) -> tuple[float, float]:
    """Best wall time and best CPU time (user + system of the child, all its threads) of ``repeat`` runs."""
    import resource

    best, best_cpu = np.inf, np.inf
    for _ in range(repeat):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
        best = min(best, dt)
        best_cpu = min(best_cpu, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))
    return best, best_cpu


def run_cli(cli: list[str], repeat: int = 3) -> dict:
    """``fit-hysteresis`` as the demo runs it (dynamics in MODEL.json, --validate), fresh processes.

    The baseline imports what the fit needs (numpy, numba and a kernel from its cache, pandas,
    scipy.optimize; cvxpy is imported only when a constraint on the weights binds, not on this recording): the
    floor no fit can go below.

    Returns
    -------
    dict
        ``seconds`` and ``cpu_seconds`` (best of ``repeat``; CPU of every thread), ``baseline``,
        ``baseline_seconds`` and ``baseline_cpu_seconds``, ``ratio``, ``goal_seconds``.
    """
    data = ROOT / "datasets" / "paper-cantilever"
    env_cmd = [sys.executable, "-c", "import os; os.environ.setdefault('OPENBLAS_NUM_THREADS', '1'); "
               "import numpy as np, pandas, scipy.optimize; from piezo_ident.models.play import play_bank; "
               "play_bank(np.zeros(3), np.zeros(1))"]
    with tempfile.TemporaryDirectory(prefix="bench_hysteresis_") as tmp:
        model = Path(tmp) / "model.json"
        subprocess.run(cli + ["fit-dynamics", str(data / "step_y_10V.csv.gz"), "--axis", "y", "-o", str(model)],
                       check=True, capture_output=True)
        dyn_only = model.read_bytes()
        cmd = cli + ["fit-hysteresis", str(data / "sine_y_10V.csv.gz"), "--axis", "y", "-o", str(model),
                     "--validate", str(data / "sine_y_5V.csv.gz")]
        best, best_cpu = np.inf, np.inf
        for _ in range(repeat):
            model.write_bytes(dyn_only)
            wall, cpu = _time_process(cmd, 1)
            best, best_cpu = min(best, wall), min(best_cpu, cpu)
    base, base_cpu = _time_process(env_cmd, repeat)
    return {"name": "fit-hysteresis sine_y_10V.csv.gz with dynamics and --validate (as the demo)",
            "seconds": best, "cpu_seconds": best_cpu,
            "baseline": "python importing numpy, numba (cached kernel), pandas, scipy.optimize",
            "baseline_seconds": base, "baseline_cpu_seconds": base_cpu, "ratio": best / base, "goal_seconds": 1.0}


def main(argv: list[str] | None = None) -> int:
    from run import _cli

    print(f"{'poles':>5} {'N':>7} {'n':>3} {'C [ms]':>8} {'numba [ms]':>11} {'1 thread':>9} {'/C':>6} {'1t/C':>6} {'diff':>8}")
    for r in run_kernel():
        print(f"{r['poles']:>5} {r['n_samples']:>7} {r['n_operators']:>3} {1e3 * r['c_s']:8.2f} {1e3 * r['numba_s']:11.2f} "
              f"{1e3 * r['numba_1thread_s']:9.2f} {r['numba_over_c']:6.2f} {r['numba_1thread_over_c']:6.2f} "
              f"{r['max_abs_diff']:8.1e}")
    row = run_cli(_cli())
    print(f"{row['name']}: {row['seconds']:.2f} s ({row['cpu_seconds']:.2f} s CPU); import floor "
          f"{row['baseline_seconds']:.2f} s ({row['baseline_cpu_seconds']:.2f} s CPU) ({row['ratio']:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.exit(main(sys.argv[1:]))
