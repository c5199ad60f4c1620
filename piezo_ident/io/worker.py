"""A function call in a second Python interpreter beside this one: the one way the chains use the second core.

:meth:`Elsewhere.start` pickles ``(function, args, kwargs)`` into a temporary folder and hands it to another
interpreter (``python -m piezo_ident.io.worker``); that one imports the function's module, calls it, pickles
its return value together with the progress lines and the warnings it raised, and says ``done`` on its
standard output; :meth:`Elsewhere.result` waits for that, says the lines and raises the warnings again here,
and returns the value.  A fresh interpreter rather than :mod:`multiprocessing`: a fork of a process that has
run a compiled parallel kernel (numba's threads) may abort, and a spawned child would re-run the caller's
script when it has no ``__main__`` guard.  Its start-up (the imports, one or two seconds) runs while this
process works.  Inside :func:`interpreters` (the demo's), an interpreter whose call is done takes the next
call instead of a new one starting: its imports are paid once.

A call that cannot be started there (its job does not pickle, no interpreter starts) is made here by
:meth:`Elsewhere.result`.  A call that raised there raises the same exception here, with the other
interpreter's traceback as a note; an interpreter that ends without answering (crashed, killed) is a
:class:`WorkerError`: the call is never silently made again here, which would hide why it failed there.
The function must be importable by name (a module-level function) and its arguments and result picklable.
"""

from __future__ import annotations

import os
import pickle
import select
import shutil
import subprocess
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

#: the reusable interpreters of the innermost :func:`interpreters` block (None outside one), and its calls
_POOL: list | None = None
_CALLS: list = []
#: how many :func:`sharing_cores` blocks this interpreter is in
_SHARING = 0
#: set to "1" in the environment of the other interpreters (:func:`cores_shared`)
ONE_THREAD_ENV = "PIEZO_IDENT_ONE_THREAD"


def second_core() -> bool:
    """Whether this process may use a second core: two or more cores in its affinity set."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores >= 2


@contextmanager
def sharing_cores() -> Iterator[None]:
    """The hysteresis fit's play bank (:func:`piezo_ident.identify.hysteresis.bank.bank_threads`) uses one
    thread here while other interpreters work beside this one (theirs use one too): each process has a core,
    and threads of two processes competing for the same cores only wait on each other.  Its results do not
    depend on the number of threads."""
    global _SHARING
    _SHARING += 1
    try:
        yield
    finally:
        _SHARING -= 1


def cores_shared() -> bool:
    """Whether this interpreter is inside :func:`sharing_cores`, or is one of the others (started with one
    thread each)."""
    return _SHARING > 0 or os.environ.get(ONE_THREAD_ENV) == "1"


@contextmanager
def interpreters() -> Iterator[None]:
    """Inside the block an interpreter that is done with its call takes the next one (:class:`Elsewhere`);
    at its end they all stop (one still at work is stopped: its call is then made here if asked for)."""
    global _POOL, _CALLS
    outer, _POOL, outer_calls, _CALLS = _POOL, [], _CALLS, []
    try:
        yield
    finally:
        pool, calls, _POOL, _CALLS = _POOL, _CALLS, outer, outer_calls
        for child in pool:                             # all told first: they end side by side
            child.stop(wait=False)
        for child in pool:
            child.stop()
        for call in calls:                             # those nobody asked for (a warm-up)
            call._clean()


def warm(*modules: str) -> None:
    """Import ``modules`` (a call that readies an interpreter of :func:`interpreters` for the next ones)."""
    import importlib

    for name in modules:
        importlib.import_module(name)


class WorkerError(RuntimeError):
    """The other interpreter ended without answering a call (crashed or killed): nothing to return."""


class _Interpreter:
    """Another interpreter serving calls one after the other (``python -m piezo_ident.io.worker``)."""

    def __init__(self):
        env = dict(os.environ)
        env[ONE_THREAD_ENV] = "1"                       # beside this one (sharing_cores)
        # the modules this interpreter sees, in its order, and not the working directory's first (-P): a
        # folder named piezo_ident where the demo runs (a source checkout) must not replace the one in use
        env["PYTHONPATH"] = os.pathsep.join(os.path.abspath(p) if p else os.getcwd() for p in sys.path)
        self.proc = subprocess.Popen([sys.executable, "-P", "-m", "piezo_ident.io.worker"], env=env, bufsize=0,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        self.call: Elsewhere | None = None            # the call it works on (None: free)

    def send(self, call: "Elsewhere", job: Path, result: Path) -> None:
        self.call = call
        self.proc.stdin.write(f"{job}\t{result}\n".encode())

    def answer(self, block: bool) -> str | None:
        """``"done"``, ``"raised"`` (the call raised: its exception is in the result file), ``""`` (the
        interpreter ended without answering), or None: not yet."""
        if not block and not select.select([self.proc.stdout], [], [], 0)[0]:
            return None
        line = self.proc.stdout.readline()
        self.call = None
        return line.strip().decode()

    def free(self) -> bool:
        """Whether it can take a call: alive, and done with the one it had (its answer kept for that one)."""
        call = self.call
        if call is not None and self.proc.poll() is None:
            answer = self.answer(block=False)
            if answer is not None:
                call.answered = answer
        return self.call is None and self.proc.poll() is None

    def stop(self, wait: bool = True) -> None:
        """End it: after the call it works on, or at once when that call is still running (killed); ``wait``:
        until it has ended (else :meth:`stop` again waits)."""
        try:
            self.proc.stdin.close()                    # it ends after the call it works on
        except OSError:
            pass
        if self.call is not None:
            self.proc.kill()
        if not wait:
            return
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class Elsewhere:
    """A call of ``function(*args, **kwargs)`` running in another interpreter (:meth:`start`).

    ``progress``, when given, is a callable of one line of text: the call gets it as its ``progress``
    argument; in the other interpreter the lines are kept and passed to it by :meth:`result`, in order.
    """

    def __init__(self, function: Callable, args: tuple, kwargs: dict, progress: Callable[[str], None] | None):
        self.function, self.args, self.kwargs, self.progress = function, args, kwargs, progress
        self.folder: Path | None = None
        self.interpreter: _Interpreter | None = None
        self.answered: str | None = None               # the interpreter's answer once read

    @classmethod
    def start(cls, function: Callable, *args, progress: Callable[[str], None] | None = None,
              **kwargs) -> "Elsewhere":
        """Start ``function(*args, **kwargs)`` in another interpreter: a free one of the :func:`interpreters`
        block, else a new one (never raises: a call that cannot be started there is made by :meth:`result`)."""
        return cls._start(function, args, kwargs, progress, new=True)

    @classmethod
    def start_if_free(cls, function: Callable, *args, **kwargs) -> "Elsewhere | None":
        """:meth:`start` in a free interpreter of the :func:`interpreters` block; None when none is free (no
        new interpreter is started)."""
        if _POOL is None or not any(i.free() for i in _POOL):
            return None
        return cls._start(function, args, kwargs, None, new=False)

    @classmethod
    def _start(cls, function: Callable, args: tuple, kwargs: dict, progress, new: bool) -> "Elsewhere":
        from piezo_ident.io.files import scratch_directory, write_bytes_atomic

        self = cls(function, args, kwargs, progress)
        try:
            self.folder = scratch_directory("piezo-ident-worker-")
            job = self.folder / "job.pickle"
            write_bytes_atomic(job, pickle.dumps((function, args, kwargs, progress is not None)))
            free = [i for i in _POOL if i.free()] if _POOL is not None else []
            if not free and not new:
                raise RuntimeError("no free interpreter")
            interpreter = free[0] if free else _Interpreter()
            if not free and _POOL is not None:
                _POOL.append(interpreter)
            if _POOL is not None:
                _CALLS.append(self)
            interpreter.send(self, job, self.folder / "result.pickle")
            if _POOL is None:
                interpreter.proc.stdin.close()          # one call, then it ends
            self.interpreter = interpreter
        except Exception:           # unpicklable, no interpreter, no temporary folder: made here instead
            self.interpreter = None
        return self

    def result(self) -> Any:
        """The call's return value (waits for the other interpreter); made here only when it could not be
        started there.

        Raises
        ------
        Exception
            What the call raised in the other interpreter (its traceback there as a note).
        WorkerError
            The other interpreter ended without an answer (it crashed or was killed).
        """
        if self.interpreter is None:
            self._clean()
            kwargs = dict(self.kwargs) if self.progress is None else dict(self.kwargs, progress=self.progress)
            return self.function(*self.args, **kwargs)
        try:
            if self.answered is None and self.interpreter.call is self:
                self.answered = self.interpreter.answer(block=True)
            if self.answered not in ("done", "raised"):
                raise WorkerError(f"the other interpreter running {self.function.__name__} ended without an "
                                  f"answer (exit status {self.interpreter.proc.poll()})")
            outcome = pickle.loads((self.folder / "result.pickle").read_bytes())
        finally:
            if _POOL is None or self.interpreter not in _POOL:
                self.interpreter.stop()
            self._clean()
        if self.answered == "raised":
            raise outcome
        value, lines, caught = outcome
        for line in lines:
            self.progress(line)
        for category, message in caught:
            warnings.warn(message, category, stacklevel=2)
        return value

    def cancel(self) -> None:
        """Stop the other interpreter's work on this call (nothing waits for it any more)."""
        i = self.interpreter
        if i is not None and i.call is self:
            i.proc.kill()
            i.proc.wait()
            if _POOL is not None and i in _POOL:
                _POOL.remove(i)
        self._clean()

    def _clean(self) -> None:
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder = None


class Spread:
    """Calls of one function spread over this interpreter and the free ones of the :func:`interpreters` block:
    each waiting call goes to an interpreter as soon as one is free (:meth:`feed`, e.g. between pieces of
    this interpreter's own work), and :meth:`results` makes here those still waiting when nothing else is left.
    No interpreter is started for them: how the calls are shared follows how long each really takes.

    Parameters
    ----------
    function : callable
        Module-level (importable by name), as for :class:`Elsewhere`.
    jobs : list of (tuple, dict)
        The calls' positional and keyword arguments, in the order of the results.
    elsewhere : bool
        False: every call is made here.
    """

    def __init__(self, function: Callable, jobs: list, elsewhere: bool = True):
        self.function, self.elsewhere = function, elsewhere
        self.cancelled = False
        self.waiting = list(enumerate(jobs))
        self.running: dict = {}
        self.done: dict = {}

    def feed(self) -> None:
        """Hand waiting calls to the interpreters that are free now."""
        while self.waiting and self.elsewhere:
            index, (args, kwargs) = self.waiting[0]
            call = Elsewhere.start_if_free(self.function, *args, **kwargs)
            if call is None:
                return
            self.waiting.pop(0)
            self.running[index] = call

    def results(self) -> list:
        """The calls' values in the order of ``jobs``: the waiting ones handed out or made here, then the others'.

        Raises
        ------
        RuntimeError
            After :meth:`cancel` (the calls were not all made).
        """
        if self.cancelled:
            raise RuntimeError("the spread calls were cancelled")
        while self.waiting:
            self.feed()
            if self.waiting:
                index, (args, kwargs) = self.waiting.pop(0)
                self.done[index] = self.function(*args, **kwargs)
        for index, call in self.running.items():
            self.done[index] = call.result()
        self.running = {}
        return [self.done[i] for i in sorted(self.done)]

    def cancel(self) -> None:
        """Stop the calls at work elsewhere; nothing more is handed out (:meth:`results` then raises)."""
        self.cancelled = True
        self.waiting = []
        for call in self.running.values():
            call.cancel()
        self.running = {}


def _run(job_file: str, result_file: str) -> None:
    """One call from a pickled job to a pickled result (in the other interpreter)."""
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


def _serve() -> None:
    """The other interpreter: a call for each ``JOB<tab>RESULT`` line on its input, ``done`` (or ``raised``, the
    exception pickled into RESULT) on its output after each; anything the calls print goes nowhere (the output
    is the answers').  It ends, the usual way, when its input is closed."""
    from piezo_ident.io.files import write_bytes_atomic

    answers = os.fdopen(os.dup(1), "w")
    sys.stdout.flush()
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)     # the calls' prints (Python's and C's) go nowhere
    for line in sys.stdin:
        job, result = line.rstrip("\n").split("\t")
        try:
            _run(job, result)
            answer = "done"
        except BaseException as exc:        # raised again in the caller, as it was raised here
            write_bytes_atomic(result, _pickled_exception(exc))
            answer = "raised"
        answers.write(answer + "\n")
        answers.flush()
    answers.close()


def _pickled_exception(exc: BaseException) -> bytes:
    """``exc`` pickled with this interpreter's traceback as a note; a :class:`WorkerError` saying what it was
    where ``exc`` itself cannot be pickled."""
    import traceback

    where = "".join(traceback.format_exception(exc))
    try:
        exc.add_note("raised in the other interpreter:\n" + where)
        return pickle.dumps(exc)
    except Exception:
        return pickle.dumps(WorkerError(f"the call raised {type(exc).__name__}: {exc}\n{where}"))


if __name__ == "__main__":
    # through the package's own module, not this __main__ copy (the pickles name their classes by module)
    from piezo_ident.io import worker

    worker._serve()
