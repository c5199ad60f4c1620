"""The step fit on holds that creep or drift: slow roots warned about, a slow right-half-plane zero refused."""

import warnings

import numpy as np
import pandas as pd
import pytest

from piezo_ident.errors import InputError, PiezoIdentWarning
from piezo_ident.identify.dynamics.checks import creep_like_message, creep_like_roots
from piezo_ident.identify.dynamics.from_files import fit_axis_dynamics
from piezo_ident.models.creep import per_decade
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.simulate.plant import paper_cantilever

TS = 1e-3


def _record(tmp_path, name, hold_s, extra):
    dev = paper_cantilever(TS)
    n = int(hold_s / TS)
    u = np.zeros(n)
    u[50:] = 5.0
    t = np.arange(n) * TS
    x = dev.simulate({"y": u, "z": 0 * u})["y"]
    y = extra(x, t) + np.random.default_rng(0).normal(0.0, 0.03, n)
    path = tmp_path / f"{name}.csv"
    pd.DataFrame({"t": t, "u_y": u, "u_z": 0 * u, "y": y}).to_csv(path, index=False)
    return path


@pytest.mark.slow
@pytest.mark.parametrize("name,extra", [
    ("creeping", lambda x, t: per_decade(0.01).simulate(x, TS)),
    ("drifting_start", lambda x, t: x + 0.5 * np.exp(-t / 20.0)),
])
def test_a_minute_of_creep_or_drift_is_named_not_taken_for_dynamics(tmp_path, name, extra):
    path = _record(tmp_path, name, 60.0, extra)
    with pytest.warns(PiezoIdentWarning, match="creep or drift of the holds"):
        fit_axis_dynamics([path], "y")


def test_a_short_step_at_rest_has_no_such_warning(tmp_path):
    path = _record(tmp_path, "plain", 0.5, lambda x, t: x)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit_axis_dynamics([path], "y")
    assert not [w for w in caught if "creep or drift" in str(w.message)]


def test_slow_right_half_plane_zero_is_told_apart_and_its_message_says_what_to_record():
    # the real record's fit: a zero at +1.2 rad/s beside the actuator's fast pole
    d = Dynamics(zeros=[1.2], poles=[-1.0, -170.0])
    rhp, slow = creep_like_roots(d)
    assert len(rhp) == 1 and "1.2" in rhp[0] and len(slow) == 1
    msg = creep_like_message(rhp, slow)
    assert "right-half-plane" in msg and "excite --creep" in msg
    assert creep_like_roots(Dynamics(zeros=[3601.0], poles=[-2328.0, -172.0])) == ([], [])


def test_refusal_is_one_input_error(monkeypatch, tmp_path):
    # the file-level fit refuses a slow right-half-plane zero (forced here: the search rarely lands on one)
    import piezo_ident.identify.dynamics.checks as checks

    path = _record(tmp_path, "plain", 0.5, lambda x, t: x)
    monkeypatch.setattr(checks, "creep_like_roots", lambda d: (["a zero at +1.2 rad/s"], []))
    with pytest.raises(InputError, match="right-half-plane zero"):
        fit_axis_dynamics([path], "y")


@pytest.mark.parametrize("name,extra", [
    # the output moves with the step, then drifts back towards its baseline during the hold: fitted, a 10 s
    # version of the ramp gave a zero at +0.07 rad/s after 53 s of search, 20 s of it a one-pole D(s) with a
    # fit of 0.4 % (warned, not refused), the decay "a step too small to identify"
    ("ramp_back", lambda x, t: x - (x[-1] - x[0]) * np.maximum(t - 0.05, 0.0) / t[-1]),
    ("decay_back", lambda x, t: x - (x[-1] - x[0]) * (1.0 - np.exp(-np.maximum(t - 0.05, 0.0) / 2.0))),
])
def test_a_hold_that_drifts_back_to_its_baseline_is_refused_with_what_to_record(tmp_path, name, extra):
    path = _record(tmp_path, name, 20.0, extra)
    with pytest.raises(InputError, match="drifted back.*excite --creep"):
        fit_axis_dynamics([path], "y")


def test_a_resonant_overshoot_is_not_taken_for_drifting_back():
    # a lightly damped resonance (88 % overshoot at 200 Hz, sampled at 1 ms) rings within the hold: the check passes it, and
    # refuses the same record drifting back
    from scipy.signal import lsim

    from piezo_ident.identify.dynamics.checks import check_step_sizes
    from piezo_ident.identify.dynamics.records import as_step_records
    from piezo_ident.identify.dynamics.rows import Problem

    n, w, z = 2000, 2 * np.pi * 200.0, 0.02
    t = np.arange(n) * TS
    u = np.where(t >= 0.05, 5.0, 0.0)
    _, ring, _ = lsim(([w * w], [1.0, 2 * z * w, w * w]), 2.8 * u, t)
    assert np.max(ring) > 1.85 * ring[-1]
    y = ring + np.random.default_rng(1).normal(0.0, 0.03, n)
    check_step_sizes(Problem.from_records(as_step_records((u, y, TS))))
    back = y - ring[-1] * np.maximum(t - 0.05, 0.0) / t[-1]
    with pytest.raises(InputError, match="drifted back"):
        check_step_sizes(Problem.from_records(as_step_records((u, back, TS))))


def test_creep_a_step_fit_holds_as_slow_pairs_is_measured_exactly():
    # D(s) C(s) / C(0) with lags of 0.2 s and 1 s (slower than 10 rad/s) and one of 0.05 s (not counted)
    from piezo_ident.identify.creep_pairs import creep_in_dynamics
    from piezo_ident.models.creep import Creep

    d0 = paper_cantilever(TS).direct("y").dynamics
    slow = Creep([0.2, 1.0], [0.004, 0.007])
    d, _ = slow.with_dynamics(d0)
    got = creep_in_dynamics(d.to_dict())
    assert got["share"] == pytest.approx(0.011, rel=1e-9) and len(got["pairs_rad_s"]) == 2
    d2, _ = Creep([0.05, 0.2, 1.0], [0.01, 0.004, 0.007]).with_dynamics(d0)
    # a faster lag moves the slow zeros a little: 1.087 % measured for the slow lags' 1.1 %
    assert creep_in_dynamics(d2.to_dict())["share"] == pytest.approx(0.011, rel=0.02)
    assert creep_in_dynamics(d0.to_dict()) is None


def test_slow_pairs_moved_out_of_d_keep_the_rest_of_the_section():
    from piezo_ident.identify.creep_pairs import without_slow_pairs
    from piezo_ident.models.creep import Creep

    d0 = paper_cantilever(TS).direct("y").dynamics          # zeros -7461, +3601; poles -2328, -172
    d, _ = Creep([0.2, 1.0], [0.004, 0.007]).with_dynamics(d0)
    sec = d.to_dict()
    nz, npl = d.zeros.size, d.poles.size
    labels = [["zero", i, "re"] for i in range(nz)] + [["pole", j, "re"] for j in range(npl)]
    m = np.diag(np.arange(1.0, len(labels) + 1))
    sec.update(orders={"zeros": nz, "poles": npl}, uncertainty={
        "zeros_std": [[float(i), 0.0] for i in range(nz)], "poles_std": [[10.0 + j, 0.0] for j in range(npl)],
        "covariance": {"parameters": labels, "matrix": m.tolist()}})
    out = without_slow_pairs(sec)
    back = Dynamics.from_dict(out)                           # D(0) = 1, or this raises
    assert np.allclose(np.sort_complex(back.zeros), np.sort_complex(d0.zeros))
    assert np.allclose(np.sort_complex(back.poles), np.sort_complex(d0.poles))
    assert np.allclose(back(1j * np.logspace(0, 4, 9)), d0(1j * np.logspace(0, 4, 9)), rtol=1e-9)
    assert out["orders"] == {"zeros": 2, "poles": 2} and out["creep_pairs_moved"]["share"] == pytest.approx(0.011)
    kept = {(lab[0], float(r[0])): k for k, (lab, r) in enumerate(zip(
        out["uncertainty"]["covariance"]["parameters"], out["uncertainty"]["zeros_std"] + out["uncertainty"]["poles_std"]))}
    # every root kept has its own deviation and its own covariance entry
    cov = np.asarray(out["uncertainty"]["covariance"]["matrix"])
    old = {("zero", float(i)): i + 1.0 for i in range(nz)} | {("pole", 10.0 + j): nz + j + 1.0 for j in range(npl)}
    assert len(kept) == 4 and all(cov[k, k] == old[key] for key, k in kept.items())
    assert without_slow_pairs(d0.to_dict()) is None
