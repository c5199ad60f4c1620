"""Build and drive the generated C controller on the host: replay sequences, time the step.

The tests and ``benchmarks/bench_export_c.py`` use this to check the C code
against :meth:`piezo_ident.control.controller.Controller.replay`; a user can run the
same check on an export before flashing it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from piezo_ident.errors import InputError
from piezo_ident.io.files import write_text_atomic

STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic")


def find_cc() -> str | None:
    """The C compiler to use: ``$CC``, else ``cc``, ``gcc`` or ``clang`` on the PATH; None when there is none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


@dataclass(frozen=True)
class CHarness:
    """A compiled harness program linked with an exported ``piezo_controller.c``.

    Attributes
    ----------
    executable : pathlib.Path
        The program (see :func:`harness_c` for its command line).
    axes : tuple of str
        The controller's axes in the order of the C arrays (read from the header).
    """

    executable: Path
    axes: tuple = ("y", "z")

    @classmethod
    def build(cls, c_dir, *, cc: str | None = None, opt: str = "-O2", extra_flags=()) -> "CHarness":
        """Compile ``harness.c`` with the export in ``c_dir`` using the strict C99 flags.

        Parameters
        ----------
        c_dir : path-like
            Directory holding ``piezo_controller.h`` and ``piezo_controller.c``;
            ``harness.c`` and the program ``harness`` are written there.
        cc : str, optional
            Compiler (default :func:`find_cc`).
        opt : str
            Optimisation flag.
        extra_flags : sequence of str
            More flags (e.g. ``-Wdouble-promotion`` for the float build).

        Raises
        ------
        InputError
            No compiler, or the code does not compile (the compiler's message is included).
        """
        c_dir = Path(c_dir)
        axes = _header_axes(c_dir / "piezo_controller.h")
        cc = cc or find_cc()
        if cc is None:
            raise InputError("no C compiler found (set CC or install cc)")
        write_text_atomic(c_dir / "harness.c", harness_c())
        exe = c_dir / "harness"
        cmd = [cc, *STRICT_FLAGS, *extra_flags, opt, "-o", str(exe),
               str(c_dir / "harness.c"), str(c_dir / "piezo_controller.c")]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise InputError(f"the exported C code does not compile with {' '.join(cmd)}: {proc.stderr.strip()}")
        return cls(exe, axes)

    def _input_file(self, directory: str, r: dict, m: dict) -> str:
        missing = [ax for ax in self.axes if ax not in r or ax not in m]
        if missing:
            raise InputError(f"give the reference and the measurement of axis {missing[0]} "
                             f"(the controller's axes are {', '.join(self.axes)})")
        rows = np.column_stack([np.asarray(r[ax], float) for ax in self.axes] +
                               [np.asarray(m[ax], float) for ax in self.axes])
        path = os.path.join(directory, "input.txt")
        fmt = " ".join(["%.17g"] * rows.shape[1]) + "\n"
        write_text_atomic(path, f"{rows.shape[0]}\n" + "".join(fmt % tuple(row) for row in rows))
        return path

    def replay(self, r: dict, m: dict) -> dict:
        """Run the C loop on ``r = {axis: r}``, ``m = {axis: m}`` (µm, shape (N,)); returns ``{axis: U}`` (V)."""
        with tempfile.TemporaryDirectory() as tmp:
            inp = self._input_file(tmp, r, m)
            proc = subprocess.run([str(self.executable), inp], capture_output=True, text=True, check=True)
        u = np.loadtxt(proc.stdout.splitlines(), ndmin=2)
        return {ax: u[:, i] for i, ax in enumerate(self.axes)}

    def ns_per_step(self, r: dict, m: dict, *, repeats: int = 200) -> float:
        """Wall-clock ns of one ``piezo_controller_step_axes`` (every axis), looping ``repeats`` times over the sequence."""
        with tempfile.TemporaryDirectory() as tmp:
            inp = self._input_file(tmp, r, m)
            proc = subprocess.run([str(self.executable), inp, str(int(repeats))], capture_output=True,
                                  text=True, check=True)
        return float(proc.stdout.split()[1])


def _header_axes(header: Path) -> tuple:
    """The axis names of an exported header, in the order of its arrays (``PIEZO_CONTROLLER_AXIS_<name> <i>``)."""
    import re

    try:
        text = header.read_text()
    except OSError as exc:
        raise InputError(f"cannot read {header}: {exc.strerror or exc}") from None
    found = sorted((int(i), name) for name, i in re.findall(r"#define PIEZO_CONTROLLER_AXIS_(\w+) (\d+)", text))
    if not found:
        raise InputError(f"{header} is not a header exported by piezo-ident (it names no axes)")
    return tuple(name for _, name in found)


def harness_c() -> str:
    """A small C driver for the generated controller: replay sequences, or time the step.

    ``harness INPUT`` reads ``N`` and then ``N`` lines ``r_0 .. r_{n-1} m_0 .. m_{n-1}``
    (µm, the axes in the header's order) from INPUT, resets the controller, steps it once per line and
    prints ``u_0 .. u_{n-1}`` (V) per line with ``%.17g``.  ``harness INPUT REPEATS`` steps
    through the sequence REPEATS times without printing and prints
    ``ns_per_step <t> checksum <sum of u>``: the wall-clock cost of one call
    of ``piezo_controller_step_axes`` (every axis).  It works with both the double
    and the float build (through ``piezo_controller_real_t``).

    Returns
    -------
    str
        The C99 source (POSIX ``clock_gettime`` for the timing).
    """
    return _HARNESS


_HARNESS = r"""/* Driver for piezo_controller.c generated by piezo-ident: replay a sequence or time the step. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "piezo_controller.h"

#define NA PIEZO_CONTROLLER_N_AXES

int main(int argc, char **argv)
{
    FILE *f;
    long n, k, rep, reps = 0;
    int a;
    double *x;
    piezo_controller_state_t s;
    piezo_controller_real_t r[NA], m[NA], u[NA];

    if (argc < 2 || (f = fopen(argv[1], "r")) == NULL || fscanf(f, "%ld", &n) != 1 || n <= 0) {
        fprintf(stderr, "usage: harness INPUT [REPEATS]; INPUT: N, then N lines r_0 .. r_n-1 m_0 .. m_n-1\n");
        return 2;
    }
    if (argc > 2) {
        reps = strtol(argv[2], NULL, 10);
    }
    x = (double *)malloc((size_t)n * 2 * NA * sizeof(double));
    if (x == NULL) {
        return 3;
    }
    for (k = 0; k < 2 * NA * n; ++k) {
        if (fscanf(f, "%lf", &x[k]) != 1) {
            fprintf(stderr, "harness: short input at value %ld\n", k);
            return 2;
        }
    }
    fclose(f);
    piezo_controller_reset(&s);
    if (reps <= 0) {
        for (k = 0; k < n; ++k) {
            const double *row = x + 2 * NA * k;
            for (a = 0; a < NA; ++a) {
                r[a] = (piezo_controller_real_t)row[a];
                m[a] = (piezo_controller_real_t)row[NA + a];
            }
            piezo_controller_step_axes(&s, r, m, u);
            for (a = 0; a < NA; ++a) {
                printf(a + 1 < NA ? "%.17g " : "%.17g\n", (double)u[a]);
            }
        }
    } else {
        struct timespec t0, t1;
        double sum = 0.0, ns;
        piezo_controller_real_t *xr = (piezo_controller_real_t *)malloc((size_t)n * 2 * NA * sizeof(*xr));
        if (xr == NULL) {
            return 3;
        }
        for (k = 0; k < 2 * NA * n; ++k) {
            xr[k] = (piezo_controller_real_t)x[k];
        }
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (rep = 0; rep < reps; ++rep) {
            for (k = 0; k < n; ++k) {
                const piezo_controller_real_t *row = xr + 2 * NA * k;
                piezo_controller_step_axes(&s, row, row + NA, u);
                for (a = 0; a < NA; ++a) {
                    sum += (double)u[a];
                }
            }
        }
        clock_gettime(CLOCK_MONOTONIC, &t1);
        ns = ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / ((double)reps * (double)n);
        printf("ns_per_step %.3f checksum %.17g\n", ns, sum);
        free(xr);
    }
    free(x);
    return 0;
}
"""
