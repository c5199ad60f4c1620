"""BLAS threads during the fits and designs: one.

The fits and designs call LAPACK thousands of times on small matrices (a step fit's R factor of a few
thousand rows by 15-30 columns, 2-60 ms of work each): a threaded BLAS splits each call across the cores and
then waits on its threads, which on a busy machine makes every call 10-100x slower (measured: ``fit_plan`` on
the demo's plan, 115 s of CPU with OpenBLAS's default of one thread per core on a loaded 2-core machine,
15.5 s with one).  The command-line interface sets ``OPENBLAS_NUM_THREADS=1`` before numpy is imported; a
user calling the library from Python gets the same: each fit and design runs inside :func:`one_blas_thread` (a
``with`` block in its body, not a decorator: warnings keep pointing at the caller's line), which limits the
BLAS libraries loaded in the process (``threadpoolctl``) for the duration of the call and restores the
previous setting afterwards (scipy is imported first: it brings its own OpenBLAS, and only libraries already
loaded can be limited).  How a limit set in one Python thread reaches the others depends on the BLAS
library (:func:`one_blas_thread`).  The results do not depend on the number of threads beyond rounding.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Iterator

_DEPTH = threading.local()


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """BLAS (OpenBLAS, MKL, BLIS) limited to one thread inside the block, the previous limits restored after.

    Nested blocks cost nothing: only the outermost one per Python thread changes the limits.  Meant for the
    library's calls from one thread (the CLI's, a user's script): threadpoolctl 3.8 and newer sets a limit for
    the calling thread where the BLAS library offers that, but where the library's setting is process-wide,
    blocks that overlap in time in different Python threads share it, and the one that closes first restores
    the caller's setting for both (their results stay the same; only their speed changes).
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
