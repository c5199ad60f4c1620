"""A function call in a second Python interpreter beside this one: the one way the chains use the second core.

:meth:`Elsewhere.start` pickles ``(function, args, kwargs)`` into a temporary folder and starts ``python -m
piezo_ident.io.worker JOB RESULT``; the child imports the function's module, calls it, and pickles its return
value together with the warnings it raised; :meth:`Elsewhere.result` waits for it, raises those warnings
again here and returns the value.  A fresh interpreter rather than :mod:`multiprocessing`: a fork of a process
that has run a compiled parallel kernel (numba's threads) may abort, and a spawned child would re-run the
caller's script when it has no ``__main__`` guard.  The child's start-up (the imports, one or two seconds)
runs while this process works.

When the child fails for any reason (it could not start, it raised, it was killed, its result does not
unpickle), :meth:`Elsewhere.result` calls the function here instead: the same call, the same result, and an
exception it raises is raised here as it would have been without the second interpreter.  The function must
be importable by name (a module-level function) and its arguments and result picklable.
"""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable


def second_core() -> bool:
    """Whether this process may use a second core: two or more cores in its affinity set."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores >= 2


@contextmanager
def sharing_cores() -> Iterator[None]:
    """The compiled parallel kernels (numba's) use one thread here while other interpreters work beside this
    one (theirs use one too): each process has a core, and threads of two processes competing for the same
    cores only wait on each other.  Their results do not depend on the number of threads."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


class Elsewhere:
    """A call of ``function(*args, **kwargs)`` running in another interpreter (:meth:`start`).

    ``progress``, when given, is a callable of one line of text: the call gets it as its ``progress``
    argument; in the other interpreter the lines are kept and passed to it by :meth:`result`, in order.
    """

    def __init__(self, function: Callable, args: tuple, kwargs: dict, progress: Callable[[str], None] | None):
        self.function, self.args, self.kwargs, self.progress = function, args, kwargs, progress
        self.folder: Path | None = None
        self.proc: subprocess.Popen | None = None

    @classmethod
    def start(cls, function: Callable, *args, progress: Callable[[str], None] | None = None,
              **kwargs) -> "Elsewhere":
        """Start ``function(*args, **kwargs)`` in a fresh interpreter (never raises: a call that cannot be
        started there is made by :meth:`result`)."""
        from piezo_ident.io.files import scratch_directory, write_bytes_atomic

        self = cls(function, args, kwargs, progress)
        try:
            self.folder = scratch_directory("piezo-ident-worker-")
            job = self.folder / "job.pickle"
            write_bytes_atomic(job, pickle.dumps((function, args, kwargs, progress is not None)))
            env = dict(os.environ)
            env.setdefault("NUMBA_NUM_THREADS", "1")        # beside this one (sharing_cores)
            self.proc = subprocess.Popen([sys.executable, "-m", "piezo_ident.io.worker", str(job),
                                          str(self.folder / "result.pickle")], env=env,
                                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except Exception:           # unpicklable, no interpreter, no temporary folder: made here instead
            self.proc = None
        return self

    def result(self) -> Any:
        """The call's return value (waits for the other interpreter; made here when it failed)."""
        outcome = None
        try:
            if self.proc is not None and self.proc.wait() == 0:
                outcome = pickle.loads((self.folder / "result.pickle").read_bytes())
        except Exception:
            outcome = None
        finally:
            self._clean()
        if outcome is None:
            kwargs = dict(self.kwargs) if self.progress is None else dict(self.kwargs, progress=self.progress)
            return self.function(*self.args, **kwargs)
        value, lines, caught = outcome
        for line in lines:
            self.progress(line)
        for category, message in caught:
            warnings.warn(message, category, stacklevel=2)
        return value

    def cancel(self) -> None:
        """Stop the other interpreter (nothing waits for it any more)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._clean()

    def _clean(self) -> None:
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder = None


def _run(job_file: str, result_file: str) -> None:
    """The other interpreter of :class:`Elsewhere`: one call from a pickled job to a pickled result."""
    from piezo_ident.errors import PiezoIdentWarning
    from piezo_ident.io.files import write_bytes_atomic

    function, args, kwargs, with_progress = pickle.loads(Path(job_file).read_bytes())
    lines: list = []
    if with_progress:
        kwargs = dict(kwargs, progress=lines.append)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", PiezoIdentWarning)       # each said again here (others: the defaults)
        value = function(*args, **kwargs)
    write_bytes_atomic(result_file, pickle.dumps((value, lines, [(w.category, str(w.message)) for w in caught])))


if __name__ == "__main__":
    # through the package's own module, not this __main__ copy (the pickles name their classes by module)
    from piezo_ident.io import worker

    worker._run(*sys.argv[1:3])
