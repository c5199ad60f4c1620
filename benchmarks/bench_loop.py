"""Benchmark: the compiled closed-loop kernel against a plain C version of the same loop.

The C function below runs exactly the loop of :func:`piezo_ident.simulate.loop._closed_loop` on
the same packed arrays (same layout, same operation order); it is compiled with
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

void closed_loop(const int64_t *pi, const double *pf, int64_t npf, const int64_t *ci, const double *cf,
                 int64_t ncf, const double *r, const double *d, const double *noise, double quantum,
                 int64_t n, double *m, double *y, double *v, double *u, double *yhat, double *e)
{
    int64_t np_ = pi[0];
    double plo = pf[0], phi = pf[1];
    double *work = malloc(sizeof(double) * npf), *cwork = malloc(sizeof(double) * ncf);
    double hprev[16], xtmp[64];
    memcpy(work, pf, sizeof(double) * npf);
    memcpy(cwork, cf, sizeof(double) * ncf);
    for (int64_t p = 0; p < np_; p++) {
        const int64_t *q = pi + 1 + 6 * p;
        int64_t nop = q[2], nx = q[4], off = q[5];
        hprev[p] = pf[off + 3 * nop + 1 + nx * nx + 2 * nx + 1 + nx];
    }
    for (int64_t k = 0; k < n; k++) {
        for (int ax = 0; ax < 2; ax++) y[2 * k + ax] = d[2 * k + ax];
        for (int64_t p = 0; p < np_; p++) {
            const int64_t *q = pi + 1 + 6 * p;
            int64_t oax = q[1], nop = q[2], nx = q[4], off = q[5];
            int64_t ao = off + 3 * nop + 1, co = ao + nx * nx + nx, dO = co + nx, xo = dO + 1;
            double acc = pf[dO] * hprev[p];
            for (int64_t j = 0; j < nx; j++) acc += pf[co + j] * work[xo + j];
            y[2 * k + oax] += acc;
        }
        for (int ax = 0; ax < 2; ax++) {
            double mk = y[2 * k + ax] + noise[2 * k + ax];
            if (quantum > 0.0) mk = nearbyint(mk / quantum) * quantum;
            m[2 * k + ax] = mk;
        }
        for (int ax = 0; ax < 2; ax++) {
            const int64_t *q = ci + 6 * ax;
            int64_t nop = q[0], nqb = q[1], nqa = q[2], ngb = q[3], nga = q[4], off = q[5];
            int64_t ro = off, wo = off + nop, so = off + 2 * nop, oo = off + 3 * nop;
            int64_t qbo = oo + 3, qao = qbo + nqb, gbo = qao + nqa, gao = gbo + ngb;
            double acc = 0.0;
            for (int64_t j = 1; j < ngb; j++) if (k - j >= 0) acc += cf[gbo + j] * v[2 * (k - j) + ax];
            for (int64_t j = 1; j < nga; j++) if (k - j >= 0) acc -= cf[gao + j] * yhat[2 * (k - j) + ax];
            yhat[2 * k + ax] = acc;
            double ek = r[2 * k + ax] - (m[2 * k + ax] - acc);
            e[2 * k + ax] = ek;
            acc = cf[qbo] * ek;
            for (int64_t j = 1; j < nqb; j++) if (k - j >= 0) acc += cf[qbo + j] * e[2 * (k - j) + ax];
            for (int64_t j = 1; j < nqa; j++) if (k - j >= 0) acc -= cf[qao + j] * v[2 * (k - j) + ax];
            double vk = acc;
            v[2 * k + ax] = vk;
            double uk = cf[oo];
            for (int64_t i = 0; i < nop; i++) {
                double s = clampd(cwork[so + i], vk - cf[ro + i], vk + cf[ro + i]);
                cwork[so + i] = s;
                uk += cf[wo + i] * s;
            }
            u[2 * k + ax] = clampd(uk, cf[oo + 1], cf[oo + 2]);
        }
        for (int64_t p = 0; p < np_; p++) {
            const int64_t *q = pi + 1 + 6 * p;
            int64_t iax = q[0], nop = q[2], delay = q[3], nx = q[4], off = q[5];
            double uin = clampd(k >= delay ? u[2 * (k - delay) + iax] : u[iax], plo, phi);
            double h = pf[off + 3 * nop];
            int64_t so = off + 2 * nop;
            for (int64_t i = 0; i < nop; i++) {
                double s = clampd(work[so + i], uin - pf[off + i], uin + pf[off + i]);
                work[so + i] = s;
                h += pf[off + nop + i] * s;
            }
            int64_t ao = off + 3 * nop + 1, bo = ao + nx * nx, xo = bo + 2 * nx + 1;
            for (int64_t i = 0; i < nx; i++) {
                double acc = pf[bo + i] * h;
                for (int64_t j = 0; j < nx; j++) acc += pf[ao + i * nx + j] * work[xo + j];
                xtmp[i] = acc;
            }
            for (int64_t i = 0; i < nx; i++) work[xo + i] = xtmp[i];
            hprev[p] = h;
        }
    }
    free(work);
    free(cwork);
}
"""


def _compile(tmp: str):
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    src = os.path.join(tmp, "loop.c")
    lib = os.path.join(tmp, "libloop.so")
    with open(src, "w") as fh:
        fh.write(C_SOURCE)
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

            def call_nb():
                _closed_loop(pp.ints, pp.floats, pc.ints, pc.floats, r, d, noise, 0.01, *outs_nb)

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
