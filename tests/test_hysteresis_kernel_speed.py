"""The play-operator kernel against a plain C loop compiled in the same run (benchmarks/bench_play.py)."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_play.py"


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_play_bank_within_2x_of_c():
    spec = importlib.util.spec_from_file_location("bench_play", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    (row,) = bench.run(sizes=(200_000,), n_operators=15, repeats=7)
    assert row["max_abs_diff"] == 0.0          # same arithmetic, bit for bit
    assert row["kernel_over_c"] < 2.0, row
    print(f"play_bank 2e5 x 15: C {1e3 * row['c_s']:.2f} ms, numba {1e3 * row['numba_kernel_s']:.2f} ms "
          f"({row['kernel_over_c']:.2f}x)")
