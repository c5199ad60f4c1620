"""CI runs the benchmark script at small sizes: it must run end to end and its kernels must agree with C."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_benchmark_smoke_run():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--smoke", "--json"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert all(row["max_abs_diff"] == 0 for row in result["play_bank"])
    assert all(row["max_abs_diff"] <= 1e-9 for row in result["closed_loop"])
    assert {f["name"].split()[0] for f in result["fits"]} == {"fit-hysteresis", "fit-dynamics"}
    assert result["startup"]["seconds"] > 0
    # the fit's play bank (second-order sections) against the C loop (direct form): equal to rounding
    assert all(row["max_abs_diff"] <= 1e-9 for row in result["hysteresis_fit"]["kernel"])
    assert result["hysteresis_fit"]["cli"]["seconds"] > result["hysteresis_fit"]["cli"]["baseline_seconds"] > 0
    # the demo's stages, read from its progress lines: each one there, together its wall time
    demo = result["demo"]
    assert set(demo["stages"]) == {"excite + simulate-plan", "fit-all", "synth-imc, validate, export",
                                   "resonant stage (beside, its own time)"}
    assert sum(v for k, v in demo["stages"].items() if "beside" not in k) <= demo["seconds"]
    assert demo["seconds"] > demo["baseline_seconds"] > 0 and demo["cpu_seconds"] > 0


@pytest.mark.slow
def test_step_fit_benchmark_smoke_run():
    """The step-fit benchmark runs, and the n+1-row search chooses what the all-rows search chooses."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_step_fit.py"), "--smoke", "--json"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(proc.stdout)["step_fit"]
    assert [r["orders"] for r in rows] == [[2, 2]]           # the paper's eq. 8 from one 10 V step
    assert all(r["cpu_seconds"] > 0 and r["baseline_cpu_seconds"] > 0 for r in rows)
