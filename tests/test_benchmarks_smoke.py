"""The benchmark scripts run and their comparisons hold functionally; their timings are reported, not tested.

Speed ratios and wall-clock limits depend on the machine's load: ``benchmarks/`` measures and reports them
(``python benchmarks/run.py``).  Here: each script's compiled kernel gives the C loop's numbers (the play
bank bit for bit, the loop and the hysteresis fit's bank to rounding), the goals table is built from the
measures as stated, the numerics comparison finds the differences it reports, and (slow) ``run.py
--smoke`` and ``bench_step_fit.py --smoke`` run end to end.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
needs_cc = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")


@needs_cc
def test_the_kernels_give_the_c_loops_numbers():
    import bench_hysteresis
    import bench_loop
    import bench_play

    (play,) = bench_play.run(sizes=(3_000,), n_operators=15, repeats=1)
    assert play["max_abs_diff"] == 0.0 and play["c_s"] > 0 and play["numba_kernel_s"] > 0
    (loop,) = bench_loop.run(sizes=(1_000,), repeat=1)
    assert loop["max_abs_diff"] <= 1e-9
    rows = bench_hysteresis.run_kernel(n_samples=2_000, n_operators=5, repeats=1)
    assert [r["poles"] for r in rows] == [2, 6] and all(r["max_abs_diff"] <= 1e-9 for r in rows)


def test_goals_table_from_the_measures():
    import run

    result = {
        "fits": [{"name": "fit-hysteresis sine_y_10V.csv.gz", "samples": 100_000, "seconds": 1.5},
                 {"name": "fit-hysteresis sine_long.csv", "samples": 1_000_000, "seconds": 3.5},
                 {"name": "fit-dynamics step_y_10V.csv.gz", "samples": 1000, "seconds": 2.0}],
        "in_process": {"seconds": 0.4, "baseline": "pandas.read_csv of the same file", "baseline_seconds": 0.05},
        "startup": {"seconds": 0.08, "baseline_seconds": 0.04},
        "demo": {"name": "piezo-ident demo", "seconds": 16.0, "baseline": "imports", "baseline_seconds": 2.0},
    }
    goals = run.goals(result, floor_seconds=1.25)
    assert [g["met"] for g in goals] == [True, True, False, True, False]
    assert [g["goal_seconds"] for g in goals] == [0.5, 2.0, 3.0, 0.1, 15.0]
    assert goals[0]["ratio"] == pytest.approx(8.0) and goals[1]["ratio"] == pytest.approx(1.2)
    assert goals[2]["goal"].startswith("fit-hysteresis 1e+06 samples")
    assert goals[4]["goal_ratio"] == pytest.approx(7.5)


def test_numerics_comparison_measures_the_differences_it_reports():
    import bench_numerics

    model = {"poles": [[-100.0, 0.0], [-50.0, 300.0], [-50.0, -300.0]], "zeros": [],
             "static_gain": 2.0, "static_gain_std": 0.01, "delay_s": 1e-4, "delay_std_s": 1e-6,
             "uncertainty": {"poles_std": [[1.0, 0.0], [0.5, 2.0], [0.5, 2.0]], "zeros_std": []}}
    moved = json.loads(json.dumps(model))
    moved["poles"][1][1] = 302.0                   # one standard deviation of its imaginary part
    moved["poles"][2][1] = -302.0
    moved["static_gain"] = 2.005                   # half a standard deviation
    same = bench_numerics._largest_difference({"y": model}, {"y": model})
    assert same == {"relative": 0.0, "in_std": 0.0}
    d = bench_numerics._largest_difference({"y": moved}, {"y": model})
    assert d["in_std"] == pytest.approx(1.0) and d["relative"] == pytest.approx(2.0 / 300.0)
    fewer = dict(model, poles=model["poles"][:1])
    assert bench_numerics._largest_difference({"y": fewer}, {"y": model})["relative"] == np.inf


def test_the_hand_written_numerics_fit_what_the_library_fits():
    """The benchmark's baseline (the hand-written LM, least squares and staircase QR, put back) reaches the
    library's fit of the same record: the step fit within 1e-3 of its standard deviations, the broadband fit
    within 0.1 of them (two optimisers, the same optimum to well within the noise)."""
    import handwritten_numerics

    from piezo_ident.identify.dynamics import StepFit, broadband, compressed, fit_broadband, frequency
    from piezo_ident.models.dynamics import Dynamics
    from tests._dyn_plants import TS, mode, prbs, record

    truth = Dynamics(zeros=[], poles=[-300.0, -2500.0])
    u = np.where(np.arange(3000) >= 300, 5.0, 0.0)
    _, y_step = record(truth, 1.5, 0, u, 0.01, seed=3)
    dyn = Dynamics(zeros=[], poles=mode(400.0, 0.05) + [complex(-900.0)])
    ub, yb = record(dyn, 1.5, 2, prbs(8_000, seed=1), 0.01, seed=2, before_v=prbs(1000, seed=3))
    saved = {m: dict(vars(m)) for m in (broadband, compressed, frequency)}

    def fits():
        step = StepFit(n_zeros=0, n_poles=2).fit((u, y_step), TS)
        bb = fit_broadband(ub, yb, TS, n_zeros=0, n_poles=3)
        return ((step.dynamics_.poles, [(r.std_re, r.std_im) for r in step.poles_std_]),
                (bb.dynamics.poles, bb.uncertainty["poles_std"]))

    lib = fits()
    try:
        handwritten_numerics.install()
        hand = fits()
    finally:
        for m, attrs in saved.items():
            for name in ("levenberg_marquardt", "least_squares_qr", "r_factor"):
                if name in attrs:
                    setattr(m, name, attrs[name])
    assert compressed.r_factor is saved[compressed]["r_factor"]
    for (lp, lstd), (hp, _), tol in ((lib[0], hand[0], 1e-3), (lib[1], hand[1], 0.1)):
        order_l, order_h = np.lexsort((lp.imag, lp.real)), np.lexsort((hp.imag, hp.real))
        lstd = np.asarray(lstd, dtype=float)[order_l]
        lp, hp = lp[order_l], hp[order_h]
        assert np.all(np.abs(lp.real - hp.real) <= tol * lstd[:, 0] + 1e-9 * np.abs(lp)), (lp, hp, lstd)
        assert np.all(np.abs(lp.imag - hp.imag) <= tol * lstd[:, 1] + 1e-9 * np.abs(lp)), (lp, hp, lstd)


@pytest.mark.slow
@needs_cc
def test_benchmark_smoke_run():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--smoke", "--json"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert all(row["max_abs_diff"] == 0 for row in result["play_bank"])
    assert all(row["max_abs_diff"] <= 1e-9 for row in result["closed_loop"])
    assert {f["name"].split()[0] for f in result["fits"]} == {"fit-hysteresis", "fit-dynamics"}
    assert all(row["max_abs_diff"] <= 1e-9 for row in result["hysteresis_fit"]["kernel"])
    assert len(result["goals"]) == 5 and all(g["seconds"] > 0 and g["baseline_seconds"] > 0 for g in result["goals"])
    # the demo's stages, read from its progress lines: each one there
    assert set(result["demo"]["stages"]) == {"excite + simulate-plan", "fit-all", "synth-imc, validate, export",
                                             "resonant stage (beside, its own time)"}


@pytest.mark.slow
def test_step_fit_benchmark_smoke_run():
    """The step-fit benchmark runs, and the n+1-row search chooses what the all-rows search chooses."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_step_fit.py"), "--smoke", "--json"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(proc.stdout)["step_fit"]
    assert [r["orders"] for r in rows] == [[2, 2]]           # the paper's eq. 8 from one 10 V step
    assert all(r["cpu_seconds"] > 0 and r["baseline_cpu_seconds"] > 0 for r in rows)
