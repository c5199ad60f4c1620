"""Benchmark: the cost of one ``piezo_controller_step`` (both axes) of the exported C code.

The controllers are the project's IMC designs for the paper cantilever (20 ms
settling time): the 2x2 IMC with cross terms (CONTROLLER.json version 2, the
default) and the decentralised one (version 1, ``--decouple off``), side by side;
the paper's static design Q = F/K when ``piezo_ident.control.imc`` is not available.  It is exported with ``export_controller(..., 'c')`` in double
and in float, compiled with ``cc -std=c99 -Wall -Wextra -Werror -pedantic -O2``
together with the harness of :mod:`piezo_ident.export.harness`, and stepped
through a closed-loop recording (r and m of the paper's step experiments)
many times; the best of several runs is reported as ns per step, next to the
200 µs sample period of the paper's dSPACE target.

Run ``python benchmarks/bench_export_c.py`` (prints a table) or call :func:`run`.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np


def _controller(decouple: str = "auto"):
    from piezo_ident.simulate.plant import paper_cantilever

    try:
        from piezo_ident.control.imc import synthesize_controller
    except ImportError:
        synthesize_controller = None
    if synthesize_controller is not None:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                res = synthesize_controller(paper_cantilever().to_model(), 0.02, decouple=decouple)
            except TypeError:  # before the 2x2 IMC
                res = synthesize_controller(paper_cantilever().to_model(), 0.02)
        ctrl = getattr(res, "controller", res)
        kind = "2x2, cross terms" if getattr(ctrl, "is_mimo", False) else "decentralised"
        return ctrl, f"imc full design, 20 ms, {kind}"
    from piezo_ident.control.controller import AxisController, Controller
    from piezo_ident.control.discrete import DiscreteTF

    pc = paper_cantilever()
    ts = pc.sample_time_s
    lam = float(np.exp(-ts / (0.02 / 3)))
    axes = {}
    for ax in "yz":
        path = pc.paths[(ax, ax)]
        bg, ag = path.dynamics.sensor_tf(ts)
        axes[ax] = AxisController(path.hysteresis.inverse(), (-10.0, 10.0), DiscreteTF([1 - lam], [1, -lam]),
                                  DiscreteTF(bg, ag))
    return Controller(ts, axes), "static design Q = F/K"


def _sequences(controller, n: int):
    from piezo_ident.simulate.loop import simulate_closed_loop
    from piezo_ident.simulate.plant import paper_cantilever

    k = np.arange(n)
    period = max(n // 4, 1)
    r = {"y": np.where((k // period) % 2 == 1, 23.0, 0.0), "z": np.where(((k + period // 2) // period) % 2 == 1, 11.0, 0.0)}
    res = simulate_closed_loop(controller, paper_cantilever(controller.sample_time_s), r,
                               rng=np.random.default_rng(1))
    return res.r, res.m


def run(n_samples: int = 20_000, repeats: int = 50, runs: int = 5) -> dict:
    """Both controllers (:func:`run_one`): ``{"mimo": ..., "decentralised": ...}``."""
    return {"mimo": run_one("auto", n_samples, repeats, runs),
            "decentralised": run_one("off", n_samples, repeats, runs)}


def run_one(decouple: str = "auto", n_samples: int = 20_000, repeats: int = 50, runs: int = 5) -> dict:
    """Export, compile and time the C step; check it against ``Controller.replay`` on the way.

    Parameters
    ----------
    n_samples : int
        Length of the closed-loop sequence (at 5 kHz; 20 000 = 4 s).
    repeats : int
        Passes over the sequence per timed run.
    runs : int
        Timed runs; the best is reported.

    Returns
    -------
    dict
        ``controller`` (which design), ``sample_period_ns``, and per float type
        (``double``, ``float``): ``ns_per_step`` (best), ``ns_per_step_runs``,
        ``fraction_of_period`` and ``max_abs_diff_v`` against the Python
        reference on the sequence; ``skipped`` when no C compiler is found.
    """
    from piezo_ident.export import export_controller
    from piezo_ident.export.harness import CHarness, find_cc

    if find_cc() is None:
        return {"skipped": "no C compiler"}
    controller, label = _controller(decouple)
    r, m = _sequences(controller, n_samples)
    ref = controller.replay(r, m)["u"]
    period_ns = controller.sample_time_s * 1e9
    out = {"controller": label, "n_samples": int(n_samples), "sample_period_ns": period_ns}
    with tempfile.TemporaryDirectory() as tmp:
        for float_type in ("double", "float"):
            d = Path(tmp) / float_type
            export_controller(controller, "c", d, float_type=float_type)
            harness = CHarness.build(d, opt="-O2")
            u = harness.replay(r, m)
            diff = max(float(np.max(np.abs(u[ax] - ref[ax]))) for ax in "yz")
            times = [harness.ns_per_step(r, m, repeats=repeats) for _ in range(runs)]
            best = min(times)
            out[float_type] = {"ns_per_step": best, "ns_per_step_runs": times,
                               "fraction_of_period": best / period_ns, "max_abs_diff_v": diff}
    return out


if __name__ == "__main__":
    for res in run().values():
        if "skipped" in res:
            print(res["skipped"])
            break
        print(f"controller: {res['controller']}; {res['n_samples']} samples; sample period "
              f"{res['sample_period_ns'] / 1e3:.0f} us")
        print(f"{'type':>7} {'ns/step':>9} {'of period':>10} {'max |U_C - U_py|':>17}")
        for t in ("double", "float"):
            row = res[t]
            print(f"{t:>7} {row['ns_per_step']:>9.1f} {row['fraction_of_period']:>10.1e} "
                  f"{row['max_abs_diff_v']:>15.1e} V")
        print("(open-loop replay of a recorded r, m: in float the IMC loop's integrator integrates rounding, "
              "so the difference grows with the length; in closed loop it stays below 1 nm of position, "
              "see tests/test_export_c.py)")
