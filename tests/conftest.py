"""Shared test fixtures (kept small on purpose)."""

from __future__ import annotations

import os

# single-threaded BLAS, as the CLI sets it: LAPACK on tiny matrices is far faster that way
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
REAL_DATA_DIR = Path(os.environ.get("PIEZO_IDENT_REAL_DATA",
                                    REPO_ROOT.parent / "shared" / "datasets" / "yan9a-piezo-micromanipulator"))


@pytest.fixture
def REAL_DATA() -> Path:  # noqa: N802 - the name says it is a fixed location
    """Folder of the real recordings (never copied into the project); skips when absent."""
    if not REAL_DATA_DIR.is_dir():
        pytest.skip(f"real recordings not available at {REAL_DATA_DIR}")
    return REAL_DATA_DIR
