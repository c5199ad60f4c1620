"""Recordings that start with the operator memory of what the device did before them.

A plan's files are played in order, so the hysteresis sweep starts with the memory its step train and
multisine left; a user's recording starts after whatever the actuator did before.  The fit's one-parameter
initial state (the states after one monotone move) cannot hold that memory: with D(s) known the delay scan
absorbed it (69 samples instead of 0 on the embedded device, 0.133 µm RMS against 20 nm of noise), and
without D(s) the start was left out as "the actuator or its sensor settling" though the input ramps from
rest.  The acceptance: the delay exact, the errors at the noise level (within 10 %), on the embedded device
and on a made-up one, with and without D(s); the samples before the input has swept its range (where the
memory matters) are fitted with a state per operator, or, when nothing explains them, left out with a
warning naming their time range; the paper-style sines fit as before.
"""

from __future__ import annotations

import gzip
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _memory_devices import DEVICES, NOISE_RMS, TS, plan_inputs, ramps, record
from piezo_ident.errors import PiezoIdentWarning
from piezo_ident.identify.hysteresis import PIFit
from piezo_ident.identify.hysteresis.memory import wiped_sample
from piezo_ident.models.dynamics import Dynamics
from piezo_ident.models.play import play_bank

#: an arbitrary history before the recording: reversals at -10, 8, -4 and 2 V, then rest at 0 V (a memory
#: staircase the one-parameter state cannot hold)
STAIRS = ramps([0.0, -10.0, 8.0, -4.0, 2.0, 0.0])


def _fit(u, y, **kw):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", PiezoIdentWarning)
        f = PIFit(**kw).fit(u, y, TS)
    return f, [str(w.message) for w in seen if issubclass(w.category, PiezoIdentWarning)]


def _evaluate(f, u, y):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", PiezoIdentWarning)
        m = f.evaluate(u, y)
    return m, [str(w.message) for w in seen if issubclass(w.category, PiezoIdentWarning)]


# --------------------------------------------------------------------------- where the memory is wiped

@settings(max_examples=60, deadline=None)
@given(turns=st.lists(st.floats(-10.0, 10.0), min_size=2, max_size=8), radius=st.floats(0.0, 12.0),
       fractions=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3), smaller=st.floats(0.0, 1.0))
def test_wiped_sample_is_where_every_initial_state_gives_the_same_state(turns, radius, fractions, smaller):
    u = ramps([0.0] + turns, n_per=40)
    k = wiped_sample(u, radius)
    # the states from any initial states within the radius of the first input, and from both ends
    p0 = np.array([u[0] - radius, u[0] + radius] + [u[0] + (2 * f - 1) * radius for f in fractions])
    states = np.column_stack([play_bank(u, [radius], [p])[:, 0] for p in p0])
    if k < u.size:
        assert np.all(states[k:] == states[k:, :1])
    if k > 0:
        # ... and not before: the states from the two ends still differ
        assert states[k - 1, 0] != states[k - 1, 1]
    # an operator of a smaller radius is wiped no later
    assert wiped_sample(u, smaller * radius) <= k


def test_wiped_sample_of_the_plan_sweep_is_where_plan_json_says():
    # the plan's sweep goes from rest up to the top and down to the bottom: every operator up to half the
    # span is wiped at the bottom (plan.json's memory_wiped_sample), smaller ones earlier
    u = plan_inputs()["hysteresis"]
    bottom = int(np.argmin(u))
    assert wiped_sample(u, 0.5 * np.ptp(u)) == bottom
    assert wiped_sample(u, 0.25 * np.ptp(u)) == int(np.argmax(u))


# --------------------------------------------------------------------------- the plan's sweep

@pytest.mark.slow
@pytest.mark.parametrize("device", sorted(DEVICES))
def test_plan_sweep_after_the_step_train_fits_at_the_noise_level_with_the_exact_delay(device):
    # the default plan, as excite writes it: on the embedded device the delay came out 69 samples (truth 0)
    path = DEVICES[device]()
    files = plan_inputs("default")
    history = np.concatenate([files["steps"], files["broadband"]])
    u = files["hysteresis"]
    y = record(path, history, u, seed=1)
    f, msgs = _fit(u, y, dynamics=path.dynamics)
    print(f"{device}: delay {f.delay_samples_}, RMS {f.metrics_.rms_error_um:.4f} µm, {msgs}")
    assert f.delay_samples_ == path.hysteresis.delay_samples
    assert f.metrics_.rms_error_um <= 1.1 * NOISE_RMS
    assert f.result_.excluded_s == [] and not msgs
    assert f.result_.initial_state_method == "estimated per operator"
    # every sample counts, the start included (the states there are the per-operator ones)
    assert f.metrics_.n_samples == u.size - f.delay_samples_
    # the held-out sweep, played next, starts with the memory the sweep left
    u_check = files["hysteresis_check"]
    m, msgs = _evaluate(f, u_check, record(path, np.concatenate([history, u]), u_check, seed=2))
    assert m.rms_error_um <= 1.1 * NOISE_RMS and not msgs


@pytest.mark.slow
@pytest.mark.parametrize("device", sorted(DEVICES))
def test_an_arbitrary_history_without_dynamics_is_not_taken_for_settling(device):
    # without D(s) the start used to be left out as "the actuator or its sensor settling" though the
    # input ramps from rest; now it is the memory, fitted per operator, and nothing is left out
    path = DEVICES[device]()
    u = plan_inputs()["hysteresis"]
    y = record(path, STAIRS, u, seed=3)
    f, msgs = _fit(u, y)
    print(f"{device}: delay {f.delay_samples_}, RMS {f.metrics_.rms_error_um:.4f} µm, {msgs}")
    assert not [m for m in msgs if "settling" in m or "transients" in m], msgs
    assert f.result_.excluded_s == [] and f.result_.initial_state_method == "estimated per operator"
    assert f.metrics_.rms_error_um <= 1.1 * NOISE_RMS


@pytest.mark.slow
def test_a_sine_after_an_arbitrary_history_with_dynamics():
    # a sine from 0 V upwards on the made-up device after the staircase; at 1 Hz its 3-sample delay is
    # determined by the data (a 0.1 Hz sine leaves every delay from 0 to 8 samples within 1 %)
    path = DEVICES["made_up"]()
    u = 10.0 * np.sin(2 * np.pi * 1.0 * np.arange(20_000) * TS)
    y = record(path, STAIRS, u, seed=4)
    f, msgs = _fit(u, y, dynamics=path.dynamics)
    assert f.delay_samples_ == 3 and not msgs
    assert f.metrics_.rms_error_um <= 1.1 * NOISE_RMS
    assert f.result_.initial_state_method == "estimated per operator"


@pytest.mark.slow
def test_a_start_that_no_memory_explains_is_left_out_with_its_time_range():
    # an error the model cannot make (a bump while the input first sweeps down, after a clean start):
    # no operator state explains it, no transient at the start either: left out, named, in s
    path = DEVICES["paper"]()
    u = plan_inputs()["hysteresis"]
    y = record(path, np.zeros(10), u, seed=5)
    t = np.arange(u.size) * TS
    wiped_s = wiped_sample(u, 0.5 * np.ptp(u)) * TS
    bump = (t > 0.5 * wiped_s) & (t < 0.8 * wiped_s)
    y[bump] += 0.4
    f, msgs = _fit(u, y, dynamics=path.dynamics)
    (t0, t1), = f.result_.excluded_s
    assert t0 == 0.0 and 0.8 * wiped_s <= t1 <= wiped_s + 0.01
    assert f.result_.initial_state_method == "left out"
    msg, = [m for m in msgs if "swept" in m]
    assert f"before its input has swept the whole range (0-{t1:.4g} s" in msg and "left out of the fit" in msg
    assert f.delay_samples_ == 0 and f.metrics_.rms_error_um <= 1.1 * NOISE_RMS


# --------------------------------------------------------------------------- as before

@pytest.mark.slow
@pytest.mark.parametrize("axis", ["y", "z"])
def test_paper_sine_recordings_fit_as_before(axis):
    # 2 periods of a 0.1 Hz sine from the centred state: the one-parameter state holds it; no new warning
    from piezo_ident.io.modelfile import load_model

    data = Path(__file__).resolve().parent.parent / "datasets" / "paper-cantilever"
    truth = load_model(data / "truth.json")
    with gzip.open(data / f"sine_{axis}_10V.csv.gz", "rt") as fh:
        rec = pd.read_csv(fh)
    dyn = Dynamics.from_dict(truth["axes"][axis]["dynamics"])
    f, msgs = _fit(rec[f"u_{axis}"].to_numpy(), rec[axis].to_numpy(), dynamics=dyn)
    assert f.delay_samples_ == 0 and not msgs and f.result_.excluded_s == []
    assert f.result_.initial_state_method == "estimated"
    assert f.metrics_.rms_error_um <= 1.02 * NOISE_RMS
