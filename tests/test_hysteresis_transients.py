"""Recordings with transients (issue #11): rest, a jump, then a sine; jumps in the middle of a record.

The simulated device is the paper's cantilever (D_y of eq. 8: a 5.8 ms pole, so a jump's transient
lasts about 40 ms).  The acceptance: the whole file, fitted as it is, is as good on the steady part
as a plain PI model fitted on the steady part alone.  Errors are measured on a held-out clean sine
(same device, other noise) and on the steady part of the record itself; the sensor noise is 20 nm,
quantised to 10 nm, so a model at the noise level leaves an RMS error of about 0.0205 µm.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.cli.main import main
from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.hysteresis import PIFit
from piezo_ident.identify.hysteresis.bank import model_output
from piezo_ident.identify.hysteresis.transients import find_jumps
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.simulate.plant import paper_cantilever

PLANT = paper_cantilever()
TS = PLANT.sample_time_s                       # 0.2 ms
NOISE_RMS = 0.0205                             # µm: 20 nm noise and 10 nm quantisation
D_Y = PLANT.direct("y").dynamics
REST_S, SINE_S, SETTLED_S = 0.3, 2.5, 0.2      # the steady part starts 0.2 s (35 time constants) after a jump


def _n(seconds: float) -> int:
    return int(round(seconds / TS))


def _sine(seconds: float, amp_v: float = 8.0, phase: float = 0.0) -> np.ndarray:
    return amp_v * np.sin(2 * np.pi * 1.0 * np.arange(_n(seconds)) * TS + phase)


def _measure(u: np.ndarray, seed: int) -> np.ndarray:
    return PLANT.simulate({"y": u, "z": np.zeros(u.size)}, np.random.default_rng(seed))["y"]


def _rest_jump_sine(seed: int = 1):
    """0 V for 0.3 s, a jump to 8 V, then a 1 Hz sine of 8 V from its crest; the steady part's first sample."""
    u = np.concatenate([np.zeros(_n(REST_S)), _sine(SINE_S, phase=np.pi / 2)])
    return u, _measure(u, seed), _n(REST_S + SETTLED_S)


def _mid_jump(seed: int = 2):
    """A 1 Hz sine of 8 V for 1.5 s (ending at 0 V), a jump to -8 V, the sine again from its trough."""
    u = np.concatenate([_sine(1.5), _sine(1.5, phase=-np.pi / 2)])
    return u, _measure(u, seed), _n(1.5 + SETTLED_S)


HELD_U = _sine(2.0)
HELD_Y = _measure(HELD_U, 99)


def _fit(u, y, dynamics=None, **kw):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", PiezoIdentWarning)
        f = PIFit(n_operators=7, dynamics=dynamics, **kw).fit(u, y, TS)
    return f, [str(w.message) for w in seen if issubclass(w.category, PiezoIdentWarning)]


def _held_out_rms(f) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PiezoIdentWarning)
        return f.evaluate(HELD_U, HELD_Y).rms_error_um


def _steady_rms(f, u, y, steady: int, dynamics=None) -> float:
    """RMS error of the model (run over the whole record from its fitted initial state) on the steady part."""
    err = (y - model_output(f.model_, u, TS, dynamics))[steady:]
    return float(np.sqrt(np.mean(err ** 2)))


# --------------------------------------------------------------------------- the jumps

@settings(max_examples=40, deadline=None)
@given(freq_hz=st.floats(0.05, 200.0), amp_v=st.floats(0.5, 10.0), mean_v=st.floats(-5.0, 5.0),
       phase=st.floats(0.0, 6.3))
def test_a_sine_of_any_frequency_or_a_triangle_has_no_jump(freq_hz, amp_v, mean_v, phase):
    t = np.arange(20_000) * TS
    assert find_jumps(mean_v + amp_v * np.sin(2 * np.pi * freq_hz * t + phase)) == []
    tri = mean_v + amp_v * (2 / np.pi) * np.arcsin(np.sin(2 * np.pi * freq_hz * t + phase))
    assert find_jumps(tri) == []


@settings(max_examples=40, deadline=None)
@given(at=st.integers(100, 19_000), size_v=st.floats(1.0, 10.0), slew=st.integers(1, 10),
       sign=st.sampled_from([-1.0, 1.0]))
def test_a_jump_inside_a_sine_is_found_where_it_is(at, size_v, slew, sign):
    # a jump of at least 10 % of the span, slewed over up to 10 samples (an amplifier's slew rate)
    t = np.arange(20_000) * TS
    u = 4.0 * np.sin(2 * np.pi * 1.0 * t)
    u[at:] += sign * size_v * np.clip((np.arange(u.size - at) + 1) / slew, 0.0, 1.0)
    jumps = find_jumps(u)
    assert len(jumps) == 1
    j = jumps[0]
    assert j.start == at and j.end == at - 1 + slew
    assert j.after_v - j.before_v == pytest.approx(sign * size_v, abs=0.05)


def test_every_step_of_a_step_train_is_a_jump_and_small_steps_are_not():
    levels = np.repeat([0.0, 5.0, -3.0, 8.0, 0.2, 0.0], 1000)
    # the last step (0.2 -> 0 V, 1.8 % of the 11 V span) is no jump
    assert [(j.start, j.before_v, j.after_v) for j in find_jumps(levels)] == [
        (1000, 0.0, 5.0), (2000, 5.0, -3.0), (3000, -3.0, 8.0), (4000, 8.0, 0.2)]


# --------------------------------------------------------------------------- the acceptance

def test_rest_then_jump_without_dynamics_is_as_good_as_the_steady_part_alone():
    u, y, steady = _rest_jump_sine()
    whole, msgs = _fit(u, y)
    plain, _ = _fit(u[steady:], y[steady:])
    # the jump's transient is named with its time range, in s: it starts at the jump (0.3 s) and the
    # window covers the 5.8 ms pole's 40 ms to the noise level, not much more
    (t0, t1), = whole.result_.excluded_s
    assert t0 == pytest.approx(REST_S, abs=TS) and 0.03 <= t1 - t0 <= 0.1
    assert any("after the jump from 0 to 8 V" in m and f"{t0:.4g}-{t1:.4g} s" in m for m in msgs), msgs
    held_whole, held_plain = _held_out_rms(whole), _held_out_rms(plain)
    print(f"held-out RMS: whole file {held_whole:.4f} µm, steady part alone {held_plain:.4f} µm")
    # as good as the plain fit of the steady part (10 %), and at the noise level (25 %)
    assert held_whole <= 1.1 * held_plain and held_whole <= 1.25 * NOISE_RMS
    assert _steady_rms(whole, u, y, steady) <= 1.25 * NOISE_RMS
    # the operator state before the jump is the one the rest left: the model follows the rest itself
    assert np.sqrt(np.mean((y - model_output(whole.model_, u))[:_n(REST_S)] ** 2)) <= 1.25 * NOISE_RMS


def test_jump_in_the_middle_of_a_record_without_dynamics():
    u, y, steady = _mid_jump()
    whole, msgs = _fit(u, y)
    plain, _ = _fit(u[steady:], y[steady:])
    jump_windows = [w for w in whole.result_.excluded_s if w[0] > 0]
    (t0, t1), = jump_windows
    assert t0 == pytest.approx(1.5, abs=TS) and 0.03 <= t1 - t0 <= 0.1
    assert any("to -8 V" in m for m in msgs), msgs
    held_whole, held_plain = _held_out_rms(whole), _held_out_rms(plain)
    print(f"held-out RMS: whole file {held_whole:.4f} µm, steady part alone {held_plain:.4f} µm")
    assert held_whole <= 1.1 * held_plain and held_whole <= 1.25 * NOISE_RMS
    assert _steady_rms(whole, u, y, steady) <= 1.25 * NOISE_RMS


def test_with_the_dynamics_known_the_transient_is_the_model():
    # the play regressors pass through D(s): nothing is left out, and the jump's samples are fitted
    for u, y, steady in (_rest_jump_sine(3), _mid_jump(4)):
        whole, msgs = _fit(u, y, dynamics=D_Y)
        assert whole.result_.excluded_s == [] and not [m for m in msgs if "transients" in m]
        assert whole.metrics_.n_samples >= u.size - whole.model_.delay_samples
        assert whole.metrics_.rms_error_um <= 1.1 * NOISE_RMS
        assert _steady_rms(whole, u, y, steady, D_Y) <= 1.1 * NOISE_RMS
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            held = whole.evaluate(HELD_U, HELD_Y).rms_error_um
        plain, _ = _fit(u[steady:], y[steady:], dynamics=D_Y)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PiezoIdentWarning)
            assert held <= 1.1 * plain.evaluate(HELD_U, HELD_Y).rms_error_um
        assert held <= 1.1 * NOISE_RMS


def test_dynamics_that_do_not_explain_the_transient_are_named():
    # the slow pole twice too fast: the transient after the jump is not the model's
    wrong = Dynamics(zeros=D_Y.zeros, poles=[p * (2.0 if abs(p) < 1000 else 1.0) for p in D_Y.poles])
    u, y, steady = _rest_jump_sine(5)
    f, msgs = _fit(u, y, dynamics=wrong)
    assert any("dynamics in the model file do not explain" in m and "after the jump" in m for m in msgs), msgs
    (t0, _), = [w for w in f.result_.excluded_s if w[0] > 0]
    assert t0 == pytest.approx(REST_S, abs=TS)


def test_validation_recording_with_a_jump_leaves_its_transient_out_of_the_errors():
    # a model fitted on a clean sine, validated on a recording with a jump
    clean_u = np.concatenate([np.zeros(_n(0.1)), _sine(2.0)])
    f, _ = _fit(clean_u, _measure(clean_u, 6), delay=0)
    u, y, steady = _rest_jump_sine(7)
    with pytest.warns(PiezoIdentWarning, match=r"held-out\.csv holds transients.*: 0\.3-0\.3\d* s \(after the jump "
                                               r"from 0 to 8 V\).*left out of the errors"):
        m = f.evaluate(u, y, recording="held-out.csv")
    assert m.max_error_um < 10 * NOISE_RMS                 # the transient is 14 µm
    assert m.n_samples < u.size - _n(0.03)


# --------------------------------------------------------------------------- through the CLI

@pytest.mark.parametrize("with_dynamics", [False, True])
def test_cli_fits_the_whole_file_with_and_without_dynamics_in_the_model_file(tmp_path, with_dynamics):
    u, y, steady = _rest_jump_sine(8)
    t = np.arange(u.size) * TS
    data = tmp_path / "rest_jump_sine.csv"
    data.write_text("t,u_y,y\n" + "\n".join(f"{a:.5f},{b:.6f},{c:.5f}" for a, b, c in zip(t, u, y)) + "\n")
    model = tmp_path / "model.json"
    if with_dynamics:
        doc = PLANT.to_model()
        for ax in doc["axes"].values():
            ax.pop("hysteresis")
            ax.pop("coupling")
        model.write_text(json.dumps(doc))
    res = CliRunner().invoke(main, ["fit-hysteresis", str(data), "--axis", "y", "-o", str(model),
                                    "--operators", "7"])
    assert res.exit_code == 0, res.output
    sec = json.loads(model.read_text())["axes"]["y"]["hysteresis"]
    excluded = sec["fit"]["transients_excluded_s"]
    if with_dynamics:
        assert excluded == [] and "transients" not in res.output
        assert sec["fit"]["dynamics_accounted"] and sec["metrics"]["rms_error_um"] <= 1.1 * NOISE_RMS
    else:
        (t0, t1), = excluded
        assert t0 == pytest.approx(REST_S, abs=TS)
        assert "warning: recording rest_jump_sine.csv holds transients" in res.output
        assert f"transients left out of the fit: {t0:.4g}-{t1:.4g} s" in res.output
        assert sec["metrics"]["rms_error_um"] <= 1.25 * NOISE_RMS
