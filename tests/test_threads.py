"""One BLAS thread inside the fits, the caller's setting restored after (piezo_ident/threads.py)."""

from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from piezo_ident.threads import one_blas_thread, single_threaded_blas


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


def test_decorated_function_sees_one_thread_and_restores_on_error():
    seen = []

    @single_threaded_blas
    def fit(fail: bool):
        seen.append(_blas_threads())
        if fail:
            raise ValueError("bad input")
        return 7

    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        assert fit(False) == 7
        try:
            fit(True)
        except ValueError:
            pass
        assert _blas_threads() == before
    assert all(all(n == 1 for n in row) for row in seen)
    assert fit.__name__ == "fit"


def test_the_library_fits_run_single_threaded():
    from piezo_ident.control.imc.synthesis import synthesize_controller
    from piezo_ident.identify.dynamics.broadband import fit_broadband
    from piezo_ident.identify.dynamics.frequency import fit_frequency_response
    from piezo_ident.identify.dynamics.miso import fit_miso
    from piezo_ident.identify.dynamics.result import fit_step_dynamics
    from piezo_ident.identify.dynamics.stepfit import StepFit
    from piezo_ident.identify.fit_all import fit_plan
    from piezo_ident.identify.hysteresis.pifit import PIFit, fit_hysteresis

    for function in (synthesize_controller, fit_broadband, fit_frequency_response, fit_miso, fit_step_dynamics,
                     StepFit.fit, fit_plan, PIFit.fit, fit_hysteresis):
        assert getattr(function, "__wrapped__", None) is not None, function.__qualname__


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
