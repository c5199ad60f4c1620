"""One BLAS thread inside the fits, the caller's setting restored after (piezo_ident/threads.py)."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from piezo_ident.threads import one_blas_thread


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_one_thread_inside_and_the_callers_limit_back_after():
    import scipy.linalg

    scipy.linalg.qr(np.eye(3))  # both BLAS libraries loaded (numpy's and scipy's)
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        with one_blas_thread():
            assert _blas_threads() and all(n == 1 for n in _blas_threads())
            with one_blas_thread():          # nested: still one, and the outer block still restores
                assert all(n == 1 for n in _blas_threads())
            assert all(n == 1 for n in _blas_threads())
        assert _blas_threads() == before


def test_a_block_left_by_an_exception_restores_the_callers_limit():
    import scipy.linalg

    scipy.linalg.qr(np.eye(3))
    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        try:
            with one_blas_thread():
                assert all(n == 1 for n in _blas_threads())
                raise ValueError("bad input")
        except ValueError:
            pass
        assert _blas_threads() == before


CALLS = [
    ("piezo_ident.control.imc.synthesis", "synthesize_controller", lambda f: f({}, 0.02)),
    ("piezo_ident.identify.dynamics.broadband", "fit_broadband", lambda f: f([1.0], [1.0], 1e-4)),
    ("piezo_ident.identify.dynamics.frequency", "fit_frequency_response", lambda f: f([1.0], [1.0])),
    ("piezo_ident.identify.dynamics.miso", "fit_miso", lambda f: f([], "y", 1e-4)),
    ("piezo_ident.identify.dynamics.result", "fit_step_dynamics", lambda f: f(None)),
    ("piezo_ident.identify.dynamics.stepfit", "StepFit", lambda f: f().fit(None)),
    ("piezo_ident.identify.fit_all", "fit_plan", lambda f: f("/nonexistent-plan", "/nonexistent/model.json")),
    ("piezo_ident.identify.hysteresis.pifit", "PIFit", lambda f: f().fit([1.0], [1.0], 1e-4)),
    ("piezo_ident.identify.hysteresis.pifit", "fit_hysteresis", lambda f: f([1.0], [1.0], 1e-4)),
]


@pytest.mark.parametrize("module,name,call", CALLS, ids=[f"{m.rsplit('.', 1)[1]}.{n}" for m, n, _ in CALLS])
def test_every_fit_and_design_runs_in_one_blas_thread(monkeypatch, module, name, call):
    # each runs its whole body inside the block, so even a call refused at once enters it
    import importlib
    from contextlib import contextmanager

    mod = importlib.import_module(module)
    entered = []

    @contextmanager
    def recording():
        entered.append(True)
        yield

    monkeypatch.setattr(mod, "one_blas_thread", recording)
    try:
        call(getattr(mod, name))
    except Exception:
        pass
    assert entered, f"{module}.{name} did not enter one_blas_thread"


def test_a_fit_warning_points_at_the_callers_line():
    import warnings

    from piezo_ident.errors import PiezoIdentWarning
    from piezo_ident.identify.dynamics import StepFit

    rng = np.random.default_rng(0)
    u = np.r_[np.zeros(300), np.full(700, 0.05)]          # a step far too small for its noise: warned
    y = 3.0 * u + rng.normal(0, 0.02, u.size)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        try:
            StepFit(n_zeros=0, n_poles=1).fit((u, y, 2e-4))
        except Exception:
            pass
    ours = [w for w in said if issubclass(w.category, PiezoIdentWarning)]
    assert ours and all(w.filename == __file__ for w in ours), [w.filename for w in ours]


def test_scipys_blas_is_limited_even_when_first_loaded_inside():
    import subprocess
    import sys

    code = ("import numpy\n"
            "from piezo_ident.threads import one_blas_thread\n"
            "from threadpoolctl import threadpool_info\n"
            "with one_blas_thread():\n"
            "    import scipy.linalg\n"
            "    print(sorted({l['num_threads'] for l in threadpool_info() if l['user_api'] == 'blas'}))\n")
    env = {k: v for k, v in __import__("os").environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == "[1]"

