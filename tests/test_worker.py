"""piezo_ident.io.worker: a call in a second interpreter gives what the call here gives, or is made here."""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

import pytest

from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.io.worker import Elsewhere

TESTS = Path(__file__).resolve().parent


@pytest.fixture
def importable():
    """The tests' helper module: the other interpreter finds it where this one does (its sys.path)."""
    import _worker_calls

    return _worker_calls


def test_a_call_runs_in_another_interpreter_its_lines_and_warnings_said_here_in_order(importable):
    lines = []
    job = Elsewhere.start(importable.where, "a", progress=lines.append)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pid, tag = job.result()
    assert pid != os.getpid() and tag == "a"
    assert lines == ["a: first", "a: second"]
    assert [(w.category, str(w.message)) for w in caught] == [(PiezoIdentWarning, "a: a warning")]
    assert job.folder is None                              # its temporary folder is gone


def test_a_call_that_fails_there_raises_its_exception_here_and_is_not_made_again(importable):
    pids = []
    job = Elsewhere.start(importable.fails, pids)
    with pytest.raises(InputError, match="x.csv has no column y") as info:
        job.result()
    assert pids == []                                       # the list of this process: the call was not made here
    assert any("raised in the other interpreter" in note and "fails" in note
               for note in getattr(info.value, "__notes__", []))
    assert job.folder is None


def test_an_interpreter_that_dies_during_the_call_is_a_worker_error(importable):
    from piezo_ident.io.worker import WorkerError

    job = Elsewhere.start(importable.dies)
    with pytest.raises(WorkerError, match="ended without an answer"):
        job.result()
    assert job.folder is None


def test_an_interpreter_that_cannot_start_means_the_call_is_made_here(importable, monkeypatch):
    monkeypatch.setattr(sys, "executable", str(TESTS / "no-such-python"))
    lines = []
    job = Elsewhere.start(importable.where, "b", progress=lines.append)
    assert job.interpreter is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        assert job.result() == (os.getpid(), "b")
    assert lines == ["b: first", "b: second"]


def test_a_fit_there_is_the_fit_here(importable):
    # the same function on the same data: the same numbers to the last bit (what fit-all's second input relies on)
    there = Elsewhere.start(importable.step_fit_section, 3)
    pid_here, here = importable.step_fit_section(3)
    pid_there, section = there.result()
    assert pid_there != pid_here == os.getpid()
    assert json.dumps(section, sort_keys=True) == json.dumps(here, sort_keys=True)


def test_a_cancelled_call_leaves_nothing(importable):
    job = Elsewhere.start(importable.step_fit_section, 4)
    folder = job.folder
    job.cancel()
    assert job.interpreter.proc.poll() is not None and not folder.exists()


def test_the_demo_that_fails_leaves_no_new_folder_and_stops_its_second_chain(tmp_path):
    from piezo_ident.pipeline import run_demo

    empty = tmp_path / "not-a-plan"
    empty.mkdir()
    out = tmp_path / "new" / "demo"
    with pytest.raises(InputError):
        run_demo(empty, out, workers=2)
    assert not (tmp_path / "new").exists()
    old = tmp_path / "old"
    (old / "resonant-stage").mkdir(parents=True)
    (old / "resonant-stage" / "report.md").write_text("before")
    with pytest.raises(InputError):
        run_demo(empty, old, workers=2)
    assert sorted(p.name for p in old.iterdir()) == ["resonant-stage"]
    assert (old / "resonant-stage" / "report.md").read_text() == "before"


def test_a_figure_drawn_there_is_the_figure_drawn_here(tmp_path):
    # the demo's report draws about half its figures in the other interpreter: the same bytes
    import numpy as np

    from piezo_ident.report.common import draw_figures, figure_static_characteristics

    u = 10 * np.sin(np.linspace(0.0, 20.0, 3000))
    rec = {"u_y": u, "y": 3 * u + 0.2 * np.cos(u), "z": 0.1 * u}
    (tmp_path / "there").mkdir()
    (tmp_path / "here").mkdir()
    there = Elsewhere.start(draw_figures, [(figure_static_characteristics, ({"y": rec}, tmp_path / "there" / "f.png"),
                                            {})])
    here = draw_figures([(figure_static_characteristics, ({"y": rec}, tmp_path / "here" / "f.png"), {})])
    assert there.result() == [tmp_path / "there" / "f.png"] and there.answered
    assert (tmp_path / "there" / "f.png").read_bytes() == here[0].read_bytes()


def test_inside_interpreters_one_that_is_done_takes_the_next_call(importable):
    import piezo_ident.io.worker as worker

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        with worker.interpreters():
            first = Elsewhere.start(importable.where, "a", progress=lambda line: None)
            pid_a, _ = first.result()
            busy = Elsewhere.start(importable.step_fit_section, 5)       # the same interpreter, at work ...
            beside = Elsewhere.start(importable.where, "c", progress=lambda line: None)    # ... so a new one
            pid_c, _ = beside.result()
            pid_b, _ = busy.result()
            pool = list(worker._POOL)
        assert pid_b == pid_a != pid_c and os.getpid() not in (pid_a, pid_c)
        assert len(pool) == 2 and all(i.proc.poll() is not None for i in pool)     # all stopped at the end
        assert worker._POOL is None


def test_a_piezo_ident_folder_where_it_runs_does_not_replace_the_one_in_use(importable, tmp_path, monkeypatch):
    # the demo run from inside another checkout: its children ran that piezo_ident (no io.worker there: each
    # call was made here, one after the other)
    (tmp_path / "piezo_ident").mkdir()
    (tmp_path / "piezo_ident" / "__init__.py").write_text("raise ImportError('the wrong piezo_ident')\n")
    monkeypatch.chdir(tmp_path)
    job = Elsewhere.start(importable.where, "d", progress=lambda line: None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        pid, _ = job.result()
    assert job.answered and pid != os.getpid()


def numba_threads() -> int:
    import numba

    return numba.get_num_threads()


def test_the_bank_uses_one_thread_while_interpreters_share_the_cores(monkeypatch):
    from piezo_ident.identify.hysteresis.bank import bank_threads
    from piezo_ident.io.worker import ONE_THREAD_ENV, cores_shared, sharing_cores

    from numba.np.ufunc import parallel

    monkeypatch.delenv(ONE_THREAD_ENV, raising=False)
    monkeypatch.setattr("numba.config.NUMBA_NUM_THREADS", 4)
    alone = bank_threads()
    # numba's setting, or (once another test of this process started numba's threading layer) its thread count
    assert not cores_shared() and alone == (numba_threads() if getattr(parallel, "_is_initialized", False) else 4)
    with sharing_cores():
        with sharing_cores():
            assert bank_threads() == 1
        assert bank_threads() == 1
    assert bank_threads() == alone
    monkeypatch.setenv(ONE_THREAD_ENV, "1")              # an interpreter started beside another
    assert cores_shared() and bank_threads() == 1


def test_spread_calls_go_to_free_interpreters_and_here_in_the_order_of_the_jobs(importable):
    import piezo_ident.io.worker as worker
    from piezo_ident.io.worker import Spread

    jobs = [((tag,), {}) for tag in "abcdef"]
    outside = Spread(importable.pid_of, jobs).results()            # no interpreters block: all made here
    assert outside == [(os.getpid(), tag) for tag in "abcdef"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        with worker.interpreters():
            busy = Elsewhere.start(importable.step_fit_section, 7)  # one interpreter at work ...
            ready = Elsewhere.start(worker.warm, "piezo_ident.errors")
            ready.result()                                           # ... and one free
            spread = Spread(importable.pid_of, jobs)
            spread.feed()
            assert len(spread.running) >= 1 and len(worker._POOL) == 2      # free ones took calls, none started
            values = spread.results()
            pool = list(worker._POOL)
            busy.result()
    assert [tag for _, tag in values] == list("abcdef")
    pids = {pid for pid, _ in values}
    assert os.getpid() in pids and len(pids) >= 2          # here, and in the free one at least
    assert len(pool) == 2                                  # results() started no interpreter either


def test_spread_without_elsewhere_and_after_cancel(importable):
    import piezo_ident.io.worker as worker
    from piezo_ident.io.worker import Spread

    jobs = [((tag,), {}) for tag in "ab"]
    with worker.interpreters():
        ready = Elsewhere.start(worker.warm, "piezo_ident.errors")
        ready.result()
        here = Spread(importable.pid_of, jobs, elsewhere=False)
        here.feed()
        assert here.running == {} and here.results() == [(os.getpid(), "a"), (os.getpid(), "b")]
        spread = Spread(importable.step_fit_section, [((8,), {})])
        spread.feed()
        assert len(spread.running) == 1
        spread.cancel()
        with pytest.raises(RuntimeError, match="cancelled"):
            spread.results()


def test_a_spread_call_that_fails_there_raises_here(importable):
    import piezo_ident.io.worker as worker
    from piezo_ident.io.worker import Spread

    pids: list = []
    with worker.interpreters():
        Elsewhere.start(worker.warm, "piezo_ident.errors").result()
        spread = Spread(importable.fails, [((pids,), {})])
        spread.feed()
        assert len(spread.running) == 1
        with pytest.raises(InputError, match="no column y"):
            spread.results()
    assert pids == []                      # the other interpreter's attempt is not seen here, and none was made here
