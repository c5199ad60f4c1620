"""Benchmark: the numba play-operator bank against a plain C loop compiled in the same run.

The C source is written to a temporary folder, compiled with ``cc -O2 -shared -fPIC``
and called through :mod:`ctypes` on the very same arrays, so both sides do the
same work (same input, radii, initial state, output layout ``(N, n)`` row-major).

Run ``python benchmarks/bench_play.py`` (prints a table) or call :func:`run`.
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

C_SOURCE = r"""
#include <stddef.h>
void play_bank(const double *u, size_t n_samples, const double *radii, size_t n_ops,
               const double *p0, double *state, double *out)
{
    for (size_t i = 0; i < n_ops; ++i) state[i] = p0[i];
    for (size_t k = 0; k < n_samples; ++k) {
        const double uk = u[k];
        double *row = out + k * n_ops;
        for (size_t i = 0; i < n_ops; ++i) {
            const double lo = uk - radii[i], hi = uk + radii[i];
            double s = state[i];
            if (s < lo) s = lo; else if (s > hi) s = hi;
            state[i] = s;
            row[i] = s;
        }
    }
}
"""


def _compile(workdir: Path) -> ctypes.CDLL:
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    src = workdir / "play_bank.c"
    lib = workdir / "libplay_bank.so"
    src.write_text(C_SOURCE)
    subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(src)], check=True,
                   capture_output=True, text=True)
    dll = ctypes.CDLL(str(lib))
    dbl = ctypes.POINTER(ctypes.c_double)
    dll.play_bank.argtypes = [dbl, ctypes.c_size_t, dbl, ctypes.c_size_t, dbl, dbl, dbl]
    dll.play_bank.restype = None
    return dll


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def _best_of(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(sizes=(100_000, 1_000_000), n_operators: int = 15, repeats: int = 7) -> list[dict]:
    """Time ``play_bank`` against the C loop.

    Parameters
    ----------
    sizes : sequence of int
        Numbers of samples N.
    n_operators : int
        Number of play operators.
    repeats : int
        Best-of repeats per timing.

    Returns
    -------
    list of dict
        One row per size: ``n_samples``, ``n_operators``, ``c_s`` (C loop into a
        preallocated array), ``numba_kernel_s`` (the compiled kernel into the same
        preallocated array), ``numba_api_s`` (public ``play_bank``, which also
        allocates its output), the ratios ``kernel_over_c`` and ``api_over_c``,
        and ``max_abs_diff`` between the C and numba outputs (must be 0).
    """
    from piezo_ident.models.play import _play_bank, kernel_input, play_bank

    rng = np.random.default_rng(1)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_play_") as tmp:
        dll = _compile(Path(tmp))
        for n_samples in sizes:
            t = np.arange(n_samples) / 5000.0
            u = 10.0 * np.sin(2 * np.pi * 1.0 * t) + 0.01 * rng.standard_normal(n_samples)
            radii = np.linspace(0.0, 9.0, n_operators)
            p0 = np.zeros(n_operators)
            out_c = np.empty((n_samples, n_operators))
            out_nb = np.empty((n_samples, n_operators))
            state = np.empty(n_operators)
            call_c = lambda: dll.play_bank(_ptr(u), n_samples, _ptr(radii), n_operators, _ptr(p0),
                                           _ptr(state), _ptr(out_c))
            # the kernel as play_bank calls it (read-only inputs: the one signature the library compiles)
            u_k, radii_k, p0_k = kernel_input(u), kernel_input(radii), kernel_input(p0)
            call_nb = lambda: _play_bank(u_k, radii_k, p0_k, out_nb)
            call_c()
            call_nb()  # compile / load from cache outside the timing
            play_bank(u[:10], radii)
            c_s = _best_of(call_c, repeats)
            nb_s = _best_of(call_nb, repeats)
            api_s = _best_of(lambda: play_bank(u, radii), repeats)
            rows.append({
                "n_samples": int(n_samples), "n_operators": int(n_operators),
                "c_s": c_s, "numba_kernel_s": nb_s, "numba_api_s": api_s,
                "kernel_over_c": nb_s / c_s, "api_over_c": api_s / c_s,
                "max_abs_diff": float(np.max(np.abs(out_c - out_nb))),
            })
    return rows


def main(argv: list[str] | None = None) -> int:
    rows = run()
    print(f"{'N':>9} {'n':>3} {'C [ms]':>8} {'numba [ms]':>11} {'API [ms]':>9} {'kernel/C':>9} {'API/C':>6} {'diff':>5}")
    for r in rows:
        print(f"{r['n_samples']:>9} {r['n_operators']:>3} {1e3 * r['c_s']:8.2f} {1e3 * r['numba_kernel_s']:11.2f} "
              f"{1e3 * r['numba_api_s']:9.2f} {r['kernel_over_c']:9.2f} {r['api_over_c']:6.2f} {r['max_abs_diff']:5.0g}")
    return 0 if all(r["kernel_over_c"] <= 2.0 and r["max_abs_diff"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
