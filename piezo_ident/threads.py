"""BLAS threads during the fits and designs: one.

The fits and designs call LAPACK thousands of times on small matrices (a step fit's R factor of a few
thousand rows by 15-30 columns, 2-60 ms of work each): a threaded BLAS splits each call across the cores and
then waits on its threads, which on a busy machine makes every call 10-100x slower (measured: ``fit_plan`` on
the demo's plan, 115 s of CPU with OpenBLAS's default of one thread per core on a loaded 2-core machine,
15.5 s with one).  The command-line interface sets ``OPENBLAS_NUM_THREADS=1`` before numpy is imported; a
user calling the library from Python gets the same through :func:`single_threaded_blas`, which limits the
BLAS libraries loaded in the process (``threadpoolctl``) for the duration of the call and restores the
previous setting afterwards (scipy is imported first: it brings its own OpenBLAS, and only libraries already
loaded can be limited).  BLAS thread counts are per process: another thread of the user's program that
calls BLAS meanwhile is limited too.  The results do not depend on the number of threads beyond rounding.
"""

from __future__ import annotations

import functools
import threading
from contextlib import contextmanager
from typing import Callable, Iterator, TypeVar

F = TypeVar("F", bound=Callable)

_DEPTH = threading.local()


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """BLAS (OpenBLAS, MKL, BLIS) limited to one thread inside the block, the previous limits restored after.

    Nested blocks cost nothing: only the outermost one (per Python thread) changes the limits.
    """
    depth = getattr(_DEPTH, "n", 0)
    if depth:
        _DEPTH.n = depth + 1
        try:
            yield
        finally:
            _DEPTH.n = depth
        return
    import scipy.linalg  # noqa: F401  (loads scipy's own BLAS now: threadpoolctl limits the libraries loaded)
    from threadpoolctl import threadpool_limits

    _DEPTH.n = 1
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        _DEPTH.n = 0


def single_threaded_blas(function: F) -> F:
    """Decorator: ``function`` runs inside :func:`one_blas_thread`."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return function(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
