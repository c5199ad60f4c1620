"""The fit's compiled play bank: chunks in threads, the d/du_prev signals leaving the loop, the cvxpy prefetch.

The bank (:func:`piezo_ident.identify.hysteresis.bank.fit_bank`) splits the operators into chunks run in
parallel Python threads, and drops the d/du_prev signals from its loop once every operator has moved and the
sensor filter has forgotten them; neither may change a single bit of what it returns.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter, lfilter_zi

from piezo_ident.identify.hysteresis.bank import fit_bank, initial_state, regressors, sensor_filter
from piezo_ident.models.dynamics import Dynamics, paper_dynamics
from piezo_ident.models.play import play_bank

TS = 2e-4
LIGHT = complex(-0.02 * 2 * np.pi * 600.0, 2 * np.pi * 600.0 * np.sqrt(1 - 0.02 ** 2))
D4 = Dynamics(zeros=[-7461.0], poles=[-172.0, -2333.0, LIGHT, LIGHT.conjugate()])
FILTERS = {"none": None, "paper y": paper_dynamics()["y"], "4 poles, zeta 0.02": D4}


def _input(n_samples: int, seed: int) -> np.ndarray:
    """A slow random sweep over about +-10 V: many reversals of every size."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_samples) * TS
    return (7.0 * np.sin(2 * np.pi * 1.3 * t + rng.uniform(0, 6)) + 3.0 * np.sin(2 * np.pi * 4.1 * t)
            + np.cumsum(rng.normal(0.0, 0.01, n_samples)))


def _bank(u, radii, u_prev, filt, rows, n_threads):
    z0, dr0, dq0 = initial_state(float(u[0]), radii, u_prev)
    out = [np.empty((rows.size, radii.size)) for _ in range(3)]
    fit_bank(u, radii, z0, dr0, dq0, filt.sos, filt.zi, rows, *out, n_threads)
    return out


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n_ops=st.integers(1, 70), seed=st.integers(0, 2 ** 16), offset=st.floats(-12.0, 12.0),
       threads=st.integers(2, 4), which=st.sampled_from(sorted(FILTERS)))
def test_threaded_chunks_give_the_same_bits_as_one_thread(n_ops, seed, offset, threads, which):
    u = _input(20_000, seed)
    radii = np.sort(np.random.default_rng(seed).uniform(0.0, 9.0, n_ops))
    radii[0] = 0.0
    filt = sensor_filter(FILTERS[which], TS)
    rows = np.arange(3, u.size, 13, dtype=np.int64)
    one = _bank(u, radii, float(u[0]) + offset, filt, rows, 1)
    many = _bank(u, radii, float(u[0]) + offset, filt, rows, threads)
    for a, b in zip(one, many):
        assert np.array_equal(a, b)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n_ops=st.integers(1, 20), seed=st.integers(0, 2 ** 16), offset=st.floats(-6.0, 6.0),
       which=st.sampled_from(sorted(FILTERS)))
def test_d_u_prev_signals_match_their_definition_after_they_leave_the_loop(n_ops, seed, offset, which):
    # d p_i / d u_prev is dq0_i until operator i first moves, 0 after; through D(s) at rest.  On 40 000
    # samples the slow pole (172 rad/s: 1e-150 after about 20 000 samples) lets the kernel drop them
    u = _input(40_000, seed)
    radii = np.sort(np.random.default_rng(seed + 1).uniform(0.0, 8.0, n_ops))
    radii[0] = 0.0
    u_prev = float(u[0]) + offset
    dyn = FILTERS[which]
    rows = np.arange(0, u.size, 20, dtype=np.int64)
    phi, d_r, d_q = regressors(u, radii, u_prev, sensor_filter(dyn, TS), rows, derivatives=True)
    z0, _, dq0 = initial_state(float(u[0]), radii, u_prev)
    p = play_bank(u, radii, z0)
    prev = np.vstack([z0, p[:-1]])
    first_move = np.where((p != prev).any(axis=0), (p != prev).argmax(axis=0), u.size)
    sq = (np.arange(u.size)[:, None] < first_move[None, :]) * dq0[None, :]
    if dyn is not None:
        b, a = dyn.sensor_tf(TS)
        sq = np.column_stack([lfilter(b, a, sq[:, i], zi=lfilter_zi(b, a) * dq0[i])[0] for i in range(n_ops)])
    np.testing.assert_allclose(d_q, sq[rows], rtol=0, atol=1e-12)
    # the regressors do not depend on the derivatives being tracked
    assert np.array_equal(phi, regressors(u, radii, u_prev, sensor_filter(dyn, TS), rows))


def test_prefetched_cvxpy_solves_the_weights_as_a_plain_import_does():
    # a fresh interpreter, so cvxpy is not imported yet: the background import starts, the solve joins it
    code = """
import sys, numpy as np
from piezo_ident.identify.hysteresis import weights
rng = np.random.default_rng(0)
phi = np.column_stack([np.linspace(-10, 10, 400), np.abs(np.linspace(-10, 10, 400))])
target = phi @ [2.0, 0.3] + 0.1 + rng.normal(0, 0.01, 400)
assert 'cvxpy' not in sys.modules
weights.prefetch_solver()
assert weights._PREFETCH['thread'].is_alive() or 'cvxpy' in sys.modules
w, c, rec = weights.constrained_weights(phi, target)
assert 'error' not in weights._PREFETCH and not weights._PREFETCH['thread'].is_alive()
print(repr(w.tolist()), repr(c), rec['status'])
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    from piezo_ident.identify.hysteresis.weights import constrained_weights

    phi = np.column_stack([np.linspace(-10, 10, 400), np.abs(np.linspace(-10, 10, 400))])
    target = phi @ [2.0, 0.3] + 0.1 + np.random.default_rng(0).normal(0, 0.01, 400)
    w, c, rec = constrained_weights(phi, target)
    assert out[-1] == "optimal" == rec["status"]
    np.testing.assert_allclose(eval(" ".join(out[:-2])), w, rtol=1e-9)
    np.testing.assert_allclose(float(out[-2]), c, rtol=1e-9, atol=1e-12)


def test_a_failed_background_import_is_not_raised_and_the_solve_imports_cvxpy_itself(monkeypatch):
    import piezo_ident.identify.hysteresis.weights as weights

    class Done:
        def join(self):
            pass

    # the background thread's failure is kept, not raised; the solve imports cvxpy itself (here it works)
    monkeypatch.setattr(weights, "_PREFETCH", {"thread": Done(), "error": ImportError("no cvxpy")})
    phi = np.column_stack([np.linspace(-1, 1, 50), np.abs(np.linspace(-1, 1, 50))])
    w, c, rec = weights.constrained_weights(phi, phi @ [1.0, 0.5])
    np.testing.assert_allclose(w, [1.0, 0.5], atol=1e-6)


def test_cvxpy_imported_without_scipy_stats_and_scipy_stats_intact_afterwards():
    code = """
import sys
from piezo_ident.identify.hysteresis import weights
weights._import_cvxpy_lean()
assert 'cvxpy' in sys.modules and 'scipy.stats' not in sys.modules
assert not [m for m in sys.modules if m.startswith('scipy.stats')]
import numpy as np, cvxpy as cp, scipy.stats
quantum_rel_entr = sys.modules['cvxpy.atoms.quantum_rel_entr']
p = np.array([0.2, 0.3, 0.5])
assert quantum_rel_entr.entropy(p) == scipy.stats.entropy(p)
assert scipy.stats.norm.cdf(0.0) == 0.5 and scipy.stats._entropy.entropy is scipy.stats.entropy
x = cp.Variable(2)
cp.Problem(cp.Minimize(cp.sum_squares(x - [1.0, 2.0])), [x >= 1.5]).solve(solver=cp.OSQP)
assert np.allclose(x.value, [1.5, 2.0], atol=1e-4)
print('ok')
"""
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "ok"


def test_a_module_wanting_more_of_scipy_stats_is_imported_the_plain_way(tmp_path):
    # another cvxpy version might take more than entropy from scipy.stats at import: then the stand-in
    # fails it, and the module is imported again with the real scipy.stats
    (tmp_path / "wants_norm").mkdir()
    (tmp_path / "wants_norm" / "__init__.py").write_text("from scipy.stats import entropy, norm\nHALF = norm.cdf(0.0)\n")
    code = f"""
import sys
sys.path.insert(0, {str(tmp_path)!r})
from piezo_ident.identify.hysteresis import weights
weights._import_cvxpy_lean('wants_norm')
import wants_norm, scipy.stats
assert wants_norm.HALF == 0.5 and wants_norm.norm is scipy.stats.norm and hasattr(scipy.stats, 'norm')
print('ok')
"""
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "ok"


def test_a_fit_that_fails_early_waits_for_the_background_import(tmp_path):
    # the fit refuses an input that never reverses before the constrained solve: fit_axis_hysteresis still
    # waits for the prefetch, so its stand-in for scipy.stats never outlives the call (scipy.signal imports it)
    rec = tmp_path / "ramp.csv"
    t = np.arange(2000) * TS
    rec.write_text("t,u_y,u_z,y,z\n" + "".join(f"{x:.4f},{20 * x:.5f},0.0,{60 * x:.5f},0.0\n" for x in t))
    code = f"""
import sys
from piezo_ident.errors import InputError
from piezo_ident.identify.hysteresis import weights
from piezo_ident.identify.hysteresis.from_files import fit_axis_hysteresis
try:
    fit_axis_hysteresis({str(rec)!r}, 'y')
except InputError:
    pass
else:
    raise SystemExit('no InputError')
assert 'thread' in weights._PREFETCH and not weights._PREFETCH['thread'].is_alive()
assert 'scipy.stats' not in sys.modules and 'cvxpy' in sys.modules
import scipy.signal, scipy.stats
assert hasattr(scipy.stats, 'scoreatpercentile')
print('ok')
"""
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "ok"


def test_a_program_with_threads_of_its_own_gets_the_plain_background_import():
    # another thread of the caller's could import scipy.stats while the stand-in is in place: no stand-in then
    code = """
import sys, threading
from piezo_ident.identify.hysteresis import weights
stop = threading.Event()
other = threading.Thread(target=stop.wait, daemon=True)
other.start()
calls = []
weights._import_cvxpy_lean = lambda *a: calls.append(a)
weights.prefetch_solver()
weights.finish_prefetch()
stop.set()
assert calls == [] and 'cvxpy' in sys.modules and 'error' not in weights._PREFETCH
print('ok')
"""
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "ok"
