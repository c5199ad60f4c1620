"""The fit's compiled play bank: chunks in threads, the d/du_prev signals leaving the loop, cvxpy imported plainly.

The bank (:func:`piezo_ident.identify.hysteresis.bank.fit_bank`) splits the operators into chunks run in
parallel Python threads, and drops the d/du_prev signals from its loop once every operator has moved and the
sensor filter has forgotten them; neither may change a single bit of what it returns.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
import sys

import numpy as np
import pytest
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


@pytest.mark.parametrize("second, solved", [(0.3, False), (-2.5, True)])
def test_the_constrained_solve_imports_cvxpy_plainly_and_leaves_scipy_stats_whole(second, solved):
    # a fresh interpreter: no stand-in module of any kind while cvxpy is imported, so scipy.stats (which cvxpy
    # itself imports) is the real package afterwards, and the solve gives what it gives in this process.  cvxpy
    # is imported only when a constraint binds (a second weight of -2.5: the partial sum goes negative)
    code = f"""
import sys, numpy as np
from piezo_ident.identify.hysteresis import weights
rng = np.random.default_rng(0)
phi = np.column_stack([np.linspace(-10, 10, 400), np.abs(np.linspace(-10, 10, 400))])
target = phi @ [2.0, {second}] + 0.1 + rng.normal(0, 0.01, 400)
assert 'cvxpy' not in sys.modules
w, c, rec = weights.constrained_weights(phi, target)
assert ('cvxpy' in sys.modules) == {solved} == (rec['attempt'] > 0)
import scipy.stats
assert scipy.stats.norm.cdf(0.0) == 0.5
print(repr(w.tolist()), repr(c), rec['status'])
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    from piezo_ident.identify.hysteresis.weights import constrained_weights

    phi = np.column_stack([np.linspace(-10, 10, 400), np.abs(np.linspace(-10, 10, 400))])
    target = phi @ [2.0, second] + 0.1 + np.random.default_rng(0).normal(0, 0.01, 400)
    w, c, rec = constrained_weights(phi, target)
    assert out[-1] == "optimal" == rec["status"]
    np.testing.assert_allclose(eval(" ".join(out[:-2])), w, rtol=1e-9)
    np.testing.assert_allclose(float(out[-2]), c, rtol=1e-9, atol=1e-12)


def test_no_module_of_the_package_replaces_entries_of_sys_modules():
    # the house rule (no stand-in modules): nothing in piezo_ident or cli assigns into sys.modules
    root = Path(__file__).resolve().parents[1]
    offenders = [str(p.relative_to(root)) for d in ("piezo_ident", "cli") for p in (root / d).rglob("*.py")
                 if "sys.modules[" in p.read_text() or "os._exit" in p.read_text()]
    assert offenders == []


def test_read_only_and_writable_inputs_share_one_compiled_signature():
    # recordings are read-only and arrays computed from them are not: numba would compile (and every command
    # load) a second signature of each kernel for the other kind; the wrappers pass read-only views
    from piezo_ident.identify.hysteresis import bank, checks, memory
    from piezo_ident.models import play

    u = np.sin(np.linspace(0.0, 12.0, 600)) * 8.0
    frozen = u.copy()
    frozen.setflags(write=False)
    radii = np.array([0.0, 1.0, 2.5])
    filt = sensor_filter(paper_dynamics()["y"], TS)
    rows = np.arange(10, 600, 7)

    def calls(x):
        play.play_bank(x, radii)
        play.pi_output(x, radii, np.array([1.0, 0.2, 0.1]))
        regressors(x, radii, 0.0, filt, rows, derivatives=True)
        bank.filter_output(x, 0.0, filt)
        checks.turning_points(x, 0.1)
        memory.wiped_sample(x, 2.0)

    kernels = (play._play_bank, play._pi_output, bank._bank_chunk, bank._sos_filter, checks._turning_kernel,
               memory._wiped)
    from numba.core import types

    calls(u)
    before = [len(k.signatures) for k in kernels]
    calls(frozen)
    assert [len(k.signatures) for k in kernels] == before
    # and what each kernel was compiled for (in this process or another test's) reads its inputs read-only
    inputs = {play._play_bank: 3, play._pi_output: 5, bank._bank_chunk: 8, bank._sos_filter: 2,
              checks._turning_kernel: 1, memory._wiped: 1}
    for k, n_in in inputs.items():
        for sig in k.signatures:
            assert all(not t.mutable for t in sig[:n_in] if isinstance(t, types.Array)), (k, sig)
