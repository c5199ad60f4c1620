"""Benchmark: the compiled closed-loop kernel against a plain C version of the same loop.

The C function below runs exactly the loop of :func:`piezo_ident.simulate.loop._closed_loop` (N axes) on
the same packed arrays (the layout's names as C macros, same operation order); it is compiled with
``cc -O2`` into a temporary directory and called through ctypes.  Both run the
2-DOF closed loop of the paper's plant (4 paths) with a hand-made static IMC
controller, on references of several lengths; the outputs are compared too.

Run ``python benchmarks/bench_loop.py`` (prints a table) or call :func:`run`.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import tempfile
import time

import numpy as np

C_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static double clampd(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* acc + sum_{j>=1} b_j x[k-j] - sum_{j>=1} a_j y[k-j]; x and y are row-major with nx and ny columns */
static double filter_output(const int64_t *rec, const double *cf, double acc, const double *x, int64_t nx, int64_t xcol,
                            const double *y, int64_t ny, int64_t ycol, int64_t k)
{
    int64_t bo = rec[FILTER_B], nb = rec[FILTER_NB], ao = rec[FILTER_A], na = rec[FILTER_NA];
    for (int64_t j = 1; j < nb; j++) if (k - j >= 0) acc += cf[bo + j] * x[nx * (k - j) + xcol];
    for (int64_t j = 1; j < na; j++) if (k - j >= 0) acc -= cf[ao + j] * y[ny * (k - j) + ycol];
    return acc;
}

void closed_loop(const int64_t *pi, const double *pf, int64_t npf, const int64_t *ci, const double *cf,
                 int64_t ncf, const double *r, const double *d, const double *noise, double quantum,
                 int64_t n, double *m, double *y, double *v, double *u, double *yhat, double *e)
{
    int64_t np_ = pi[PLANT_N_PATHS], na = pi[PLANT_N_AXES], nt = 2 * na * na;
    int64_t rest = PLANT_U_LIMITS + 2 * na;
    double *work = malloc(sizeof(double) * npf), *cwork = malloc(sizeof(double) * ncf);
    double *own = calloc((size_t)(n * nt), sizeof(double));
    double hprev[64], xtmp[64];
    memcpy(work, pf, sizeof(double) * npf);
    memcpy(cwork, cf, sizeof(double) * ncf);
    for (int64_t p = 0; p < np_; p++) hprev[p] = pf[pi[PLANT_HEADER + PATH_INTS * p + PATH_H_REST]];
    for (int64_t k = 0; k < n; k++) {
        for (int64_t ax = 0; ax < na; ax++) y[na * k + ax] = d[na * k + ax];
        for (int64_t p = 0; p < np_; p++) {
            const int64_t *q = pi + PLANT_HEADER + PATH_INTS * p;
            int64_t nx = q[PATH_NX], co = q[PATH_C], xo = q[PATH_X];
            double acc = pf[q[PATH_D]] * hprev[p];
            for (int64_t j = 0; j < nx; j++) acc += pf[co + j] * work[xo + j];
            y[na * k + q[PATH_OUT_AXIS]] += acc;
        }
        for (int64_t ax = 0; ax < na; ax++) {
            double mk = y[na * k + ax] + noise[na * k + ax];
            if (quantum > 0.0) mk = nearbyint(mk / quantum) * quantum;
            m[na * k + ax] = mk;
        }
        /* the table entry (a, o) is at CTRL_HEADER + na * AXIS_INTS + (a * na + o) * TERM_INTS; own first */
        for (int64_t a = 0; a < na; a++) {
            double yh = 0.0;
            for (int64_t t = 0; t < na; t++) {
                int64_t o = t == 0 ? a : (t <= a ? t - 1 : t);
                const int64_t *q = ci + CTRL_HEADER + na * AXIS_INTS + (a * na + o) * TERM_INTS;
                if (!q[TERM_PRESENT]) continue;
                int64_t col = 2 * (a * na + o) + 1;
                double g = filter_output(q + TERM_G, cf, 0.0, v, na, o, own, nt, col, k);
                own[nt * k + col] = g;
                yh = t == 0 ? g : yh + g;
            }
            yhat[na * k + a] = yh;
            e[na * k + a] = r[na * k + a] - (m[na * k + a] - yh);
        }
        for (int64_t a = 0; a < na; a++) {
            double vk = 0.0;
            for (int64_t t = 0; t < na; t++) {
                int64_t o = t == 0 ? a : (t <= a ? t - 1 : t);
                const int64_t *q = ci + CTRL_HEADER + na * AXIS_INTS + (a * na + o) * TERM_INTS;
                if (!q[TERM_PRESENT]) continue;
                int64_t col = 2 * (a * na + o);
                double x = filter_output(q + TERM_Q, cf, cf[q[TERM_Q + FILTER_B]] * e[na * k + o], e, na, o,
                                         own, nt, col, k);
                own[nt * k + col] = x;
                vk = t == 0 ? x : vk + x;
            }
            v[na * k + a] = vk;
            const int64_t *q = ci + CTRL_HEADER + AXIS_INTS * a;
            int64_t nop = q[AXIS_N_OPS], ro = q[AXIS_RADII], wo = q[AXIS_WEIGHTS], so = q[AXIS_STATE];
            double uk = cf[q[AXIS_OFFSET]];
            for (int64_t i = 0; i < nop; i++) {
                double s = clampd(cwork[so + i], vk - cf[ro + i], vk + cf[ro + i]);
                cwork[so + i] = s;
                uk += cf[wo + i] * s;
            }
            u[na * k + a] = clampd(uk, cf[q[AXIS_U_LOW]], cf[q[AXIS_U_HIGH]]);
        }
        for (int64_t p = 0; p < np_; p++) {
            const int64_t *q = pi + PLANT_HEADER + PATH_INTS * p;
            int64_t iax = q[PATH_IN_AXIS], delay = q[PATH_DELAY];
            double uin = clampd(k >= delay ? u[na * (k - delay) + iax] : pf[rest + iax], pf[PLANT_U_LIMITS + 2 * iax],
                                pf[PLANT_U_LIMITS + 2 * iax + 1]);
            int64_t nop = q[PATH_N_OPS], ro = q[PATH_RADII], wo = q[PATH_WEIGHTS], so = q[PATH_STATE];
            double h = pf[q[PATH_OFFSET]];
            for (int64_t i = 0; i < nop; i++) {
                double s = clampd(work[so + i], uin - pf[ro + i], uin + pf[ro + i]);
                work[so + i] = s;
                h += pf[wo + i] * s;
            }
            int64_t md = q[PATH_W_DELAY];
            if (md > 0) {
                int64_t slot = q[PATH_W_BUF] + k % md;
                double w = work[slot];
                work[slot] = h;
                h = w;
            }
            int64_t nx = q[PATH_NX], ao = q[PATH_A], bo = q[PATH_B], xo = q[PATH_X];
            for (int64_t i = 0; i < nx; i++) {
                double acc = pf[bo + i] * h;
                for (int64_t j = 0; j < nx; j++) acc += pf[ao + i * nx + j] * work[xo + j];
                xtmp[i] = acc;
            }
            for (int64_t i = 0; i < nx; i++) work[xo + i] = xtmp[i];
            hprev[p] = h;
        }
    }
    free(own);
    free(work);
    free(cwork);
}
"""


def _layout_defines() -> str:
    """The packed-array layout (piezo_ident.simulate.loop, piezo_ident.control.realtime) as C macros."""
    from piezo_ident.control import realtime
    from piezo_ident.simulate import loop

    out = []
    for mod, prefixes in ((loop, ("PLANT_", "PATH_")), (realtime, ("CTRL_", "AXIS_", "FILTER_", "TERM_"))):
        names = sorted(n for n in vars(mod) if n.isupper() and n.startswith(prefixes))
        out += [f"#define {n} {int(getattr(mod, n))}\n" for n in names]
    return "".join(out)


def _compile(tmp: str):
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    src = os.path.join(tmp, "loop.c")
    lib = os.path.join(tmp, "libloop.so")
    with open(src, "w") as fh:
        fh.write(_layout_defines() + C_SOURCE)
    subprocess.run([cc, "-O2", "-shared", "-fPIC", src, "-o", lib, "-lm"], check=True)
    so = ctypes.CDLL(lib)
    pd = ctypes.POINTER(ctypes.c_double)
    pl = ctypes.POINTER(ctypes.c_int64)
    so.closed_loop.argtypes = [pl, pd, ctypes.c_int64, pl, pd, ctypes.c_int64, pd, pd, pd, ctypes.c_double,
                               ctypes.c_int64, pd, pd, pd, pd, pd, pd]
    so.closed_loop.restype = None
    return so


def _ptr(a: np.ndarray, kind):
    return a.ctypes.data_as(ctypes.POINTER(kind))


def _setup():
    from piezo_ident.control.controller import AxisController, Controller
    from piezo_ident.control.discrete import DiscreteTF
    from piezo_ident.simulate.loop import pack_controller, pack_plant
    from piezo_ident.simulate.plant import paper_cantilever

    plant = paper_cantilever()
    ts = plant.sample_time_s
    alpha = float(np.exp(-ts / (0.02 / 3)))
    axes = {}
    for ax in ("y", "z"):
        path = plant.direct(ax)
        b, a = path.dynamics.sensor_tf(ts)
        axes[ax] = AxisController(path.hysteresis.inverse(), (-10.0, 10.0), DiscreteTF([1 - alpha], [1.0, -alpha]),
                                  DiscreteTF(b, a))
    return pack_plant(plant), pack_controller(Controller(ts, axes))


def _signals(n: int, rng: np.random.Generator):
    r = np.zeros((n, 2))
    seg = max(n // 10, 1)
    for i in range(0, n, seg):
        r[i:, 0] = rng.uniform(0, 25)
        r[i:, 1] = rng.uniform(0, 25)
    return r, np.zeros((n, 2)), rng.standard_normal((n, 2)) * 0.02


def _best(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(sizes=(5_000, 50_000, 500_000), repeat: int = 5) -> list[dict]:
    """Time the numba kernel and the C loop on closed-loop runs of ``sizes`` samples (both axes).

    Returns
    -------
    list of dict
        Per size: ``n_samples``, ``simulated_s`` (at 5 kHz), ``numba_s``, ``c_s``, ``ratio``
        (numba / C) and ``max_abs_diff_um`` between the two sensor outputs.
    """
    from piezo_ident.simulate.loop import _closed_loop

    pp, pc = _setup()
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        so = _compile(tmp)
        for n in sizes:
            r, d, noise = _signals(int(n), rng)
            outs_nb = [np.zeros((n, 2)) for _ in range(6)]
            outs_c = [np.zeros((n, 2)) for _ in range(6)]
            w = np.zeros((n, 2))   # the internal models' input (v without `forward`): the C loop has none

            def call_nb():
                m, y, v, u, yhat, e = outs_nb
                _closed_loop(pp.ints, pp.floats, pc.ints, pc.floats, r, d, noise, 0.01, m, y, v, w, u, yhat, e)

            def call_c():
                so.closed_loop(_ptr(pp.ints, ctypes.c_int64), _ptr(pp.floats, ctypes.c_double), pp.floats.size,
                               _ptr(pc.ints, ctypes.c_int64), _ptr(pc.floats, ctypes.c_double), pc.floats.size,
                               _ptr(r, ctypes.c_double), _ptr(d, ctypes.c_double), _ptr(noise, ctypes.c_double),
                               0.01, n, *[_ptr(o, ctypes.c_double) for o in outs_c])

            call_nb()  # compile / load from cache
            t_nb = _best(call_nb, repeat)
            t_c = _best(call_c, repeat)
            diff = float(max(np.max(np.abs(a - b)) for a, b in zip(outs_nb, outs_c)))
            rows.append({"n_samples": int(n), "simulated_s": n * pp.sample_time_s, "numba_s": t_nb, "c_s": t_c,
                         "ratio": t_nb / t_c, "max_abs_diff": diff})
    return rows


if __name__ == "__main__":
    print(f"{'samples':>9} {'sim. s':>7} {'numba ms':>9} {'C ms':>8} {'numba/C':>8} {'max diff':>9}")
    for row in run():
        print(f"{row['n_samples']:>9d} {row['simulated_s']:>7.1f} {row['numba_s'] * 1e3:>9.2f} "
              f"{row['c_s'] * 1e3:>8.2f} {row['ratio']:>8.2f} {row['max_abs_diff']:>9.1e}")
