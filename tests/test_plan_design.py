"""The experiment plan's design (issue #14): what each file holds, and that it is safe to play on the rig."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezo_ident.errors import InputError
from piezo_ident.identify.plan import (BROADBAND_AMPLITUDE, BROADBAND_MAX_FRACTION, MIN_MOVE_S, REST_S,
                                       STEP_HOLD_S, SWEEP_FULL_RANGE_S, design_plan)
from piezo_ident.identify.steps import find_steps
from piezo_ident.io.modelfile import operating_voltage


@pytest.fixture(scope="module")
def plan():
    return design_plan()


def _files(plan, kind):
    return [e for e in plan.experiments if e.kind == kind]


def test_default_plan_has_every_experiment_of_both_axes_within_three_minutes(plan):
    names = [e.file for e in plan.experiments]
    assert names == ["steps_y.csv", "broadband_y.csv", "hysteresis_y.csv", "hysteresis_y_check.csv",
                     "steps_z.csv", "broadband_z.csv", "hysteresis_z.csv", "hysteresis_z_check.csv"]
    assert plan.total_duration_s <= 180.0
    for e in plan.experiments:
        assert e.duration_s == pytest.approx(e.n_samples * plan.sample_time_s)
        assert e.purpose and e.inputs_sha256


def test_every_file_rests_at_the_operating_voltage_at_both_ends_and_holds_the_other_input(plan):
    rest = int(round(REST_S / plan.sample_time_s))
    for e in plan.experiments:
        other = "z" if e.axis == "y" else "y"
        u, held = e.inputs[e.axis], e.inputs[other]
        op = plan.operating_voltage_v[e.axis]
        assert np.all(u[:rest] == op) and np.all(u[-rest:] == op), e.file
        assert np.all(held == plan.operating_voltage_v[other]), e.file
        lo, hi = plan.voltage_limits_v[e.axis]
        assert lo <= u.min() and u.max() <= hi, e.file


def test_each_file_fits_the_direct_and_the_cross_path_of_its_input(plan):
    by = {e.file: e for e in plan.experiments}
    assert by["steps_y.csv"].fits == ("axes.y.dynamics", "axes.z.coupling.y.dynamics")
    assert by["hysteresis_z.csv"].fits == ("axes.z.hysteresis", "axes.y.coupling.z.hysteresis")
    assert by["hysteresis_z_check.csv"].fits == ()
    assert by["hysteresis_z_check.csv"].validates == ("axes.z.hysteresis", "axes.y.coupling.z.hysteresis")
    fitted = {s for e in plan.experiments for s in e.fits}
    # every direct and every coupling path, both parts
    assert fitted == {f"axes.{o}.{p}" for o in "yz" for p in ("hysteresis", "dynamics")} | {
        f"axes.{o}.coupling.{i}.{p}" for i, o in (("y", "z"), ("z", "y")) for p in ("hysteresis", "dynamics")}


def test_hysteresis_sweeps_are_slow_smooth_and_cover_the_range(plan):
    ts = plan.sample_time_s
    for e in _files(plan, "hysteresis") + _files(plan, "hysteresis_check"):
        u = e.inputs[e.axis]
        lo, hi = plan.voltage_limits_v[e.axis]
        assert u.max() == hi and u.min() == lo, e.file
        speed = np.abs(np.diff(u)) / ts
        # a raised-cosine move of the whole range in SWEEP_FULL_RANGE_S peaks at pi/2 times its mean speed
        # (1 µV of rounding per sample on top)
        assert speed.max() <= np.pi / 2 * (hi - lo) / SWEEP_FULL_RANGE_S + 2e-6 / ts, e.file
        # zero speed at every turning point: no jerk at a reversal
        for k in e.details["turning_point_samples"]:
            assert speed[k] <= 1e-3 * speed.max() + 2e-6 / ts, (e.file, k)
        # the speed never jumps: its change per sample is that of the shortest, largest raised cosine
        accel = np.abs(np.diff(u, 2)) / ts**2
        assert accel.max() <= np.pi**2 / 2 * (hi - lo) / (SWEEP_FULL_RANGE_S * MIN_MOVE_S) + 4e-6 / ts**2


def test_hysteresis_sweep_reverses_at_many_levels_on_both_branches_and_the_check_is_different(plan):
    fit = _files(plan, "hysteresis")[0].details["turning_points_v"]
    check = _files(plan, "hysteresis_check")[0].details["turning_points_v"]
    tops = {round(b, 6) for a, b, c in zip(fit, fit[1:], fit[2:]) if b > a and b > c}
    bottoms = {round(b, 6) for a, b, c in zip(fit, fit[1:], fit[2:]) if b < a and b < c}
    assert len(tops) >= 4 and len(bottoms) >= 4, (tops, bottoms)          # reversal levels on both branches
    assert fit[:2] == [10.0, -10.0] and check[:2] == [10.0, -10.0]          # a full swing wipes the memory
    assert set(np.round(check[2:], 6)) - set(np.round(fit, 6))              # the held-out file has levels of its own
    for e in _files(plan, "hysteresis") + _files(plan, "hysteresis_check"):
        k = e.details["memory_wiped_sample"]
        assert e.inputs[e.axis][k - 1] == plan.voltage_limits_v[e.axis][0]   # the low limit reached just before


def test_step_train_is_genuine_steps_of_several_sizes_in_both_directions(plan):
    ts = plan.sample_time_s
    for e in _files(plan, "steps"):
        u = e.inputs[e.axis]
        jumps = np.flatnonzero(np.diff(u) != 0)
        levels = e.details["levels_v"]
        assert jumps.size == len(levels)                                    # each change is one sample
        sizes = np.diff(np.concatenate([[u[0]], u[jumps + 1]]))
        assert np.sum(sizes > 0) >= 4 and np.sum(sizes < 0) >= 4
        assert len({round(abs(s), 6) for s in sizes}) >= 4
        span = np.ptp(plan.voltage_limits_v[e.axis])
        assert np.min(np.abs(sizes)) >= 0.25 * span - 1e-9                 # large enough for a weak cross path
        assert np.min(np.diff(jumps)) == int(round(STEP_HOLD_S / ts))
        found = find_steps(u, u.copy(), ts)                                 # the fit's own step detector
        assert len(found) == len(levels)


def test_broadband_is_a_small_centred_multisine_up_to_most_of_nyquist(plan):
    ts = plan.sample_time_s
    for e in _files(plan, "broadband"):
        u = e.inputs[e.axis] - plan.operating_voltage_v[e.axis]
        half = min(np.subtract(plan.voltage_limits_v[e.axis], plan.operating_voltage_v[e.axis]) * [-1, 1])
        assert np.max(np.abs(u)) <= BROADBAND_AMPLITUDE * half + 1e-6
        d = e.details
        n, k0 = d["period_samples"], d["first_steady_sample"]
        steady = u[k0:k0 + d["steady_periods"] * n]
        assert abs(np.mean(steady)) < 1e-3 * BROADBAND_AMPLITUDE * half
        assert np.allclose(steady[:n], steady[-n:], atol=1e-6)                  # periodic
        spec = np.abs(np.fft.rfft(steady[:n])) ** 2
        lines = np.round(np.array(d["lines_hz"]) * n * ts).astype(int)
        assert spec[lines].sum() >= 0.999 * spec.sum()                         # power only at the lines
        assert d["band_hz"][1] >= 0.95 * BROADBAND_MAX_FRACTION / ts >= 0.3 / ts   # >= 60 % of Nyquist
        assert d["crest_factor"] < 3.0


def test_unipolar_limits_centre_the_plan_on_the_middle_of_the_range():
    plan = design_plan(voltage_limits=(0.0, 100.0))
    assert plan.operating_voltage_v == {"y": 50.0, "z": 50.0}
    for e in plan.experiments:
        for ax in "yz":
            u = e.inputs[ax]
            assert 0.0 <= u.min() and u.max() <= 100.0
            assert u[0] == u[-1] == 50.0
    sweep = _files(plan, "hysteresis")[0].inputs["y"]
    assert sweep.min() == 0.0 and sweep.max() == 100.0
    bb = _files(plan, "broadband")[0].inputs["y"]
    assert abs(np.mean(bb) - 50.0) < 0.05 and np.ptp(bb) <= 2 * BROADBAND_AMPLITUDE * 50.0 + 1e-6


def test_asymmetric_limits_scale_each_side_of_the_operating_voltage_to_its_own_limit():
    plan = design_plan(voltage_limits={"y": (-5.0, 10.0), "z": (-30.0, 150.0)})
    assert plan.operating_voltage_v == {"y": 0.0, "z": operating_voltage((-30.0, 150.0))}
    for e in _files(plan, "hysteresis"):
        lo, hi = plan.voltage_limits_v[e.axis]
        assert e.inputs[e.axis].min() == lo and e.inputs[e.axis].max() == hi


def test_duration_options_scale_the_rig_time():
    totals = {d: design_plan(duration=d).total_duration_s for d in ("short", "default", "long")}
    assert totals["short"] < totals["default"] < totals["long"]
    assert totals["short"] == pytest.approx(totals["default"] / 2, rel=0.15)
    assert totals["long"] == pytest.approx(totals["default"] * 2, rel=0.15)
    assert design_plan(duration=1.5).duration == "x1.5"
    assert design_plan(duration="0.5").duration == "short"


def test_one_axis_plan_still_writes_both_inputs():
    plan = design_plan(drive=("z",))
    assert [e.axis for e in plan.experiments] == ["z"] * 4
    assert all(np.all(e.inputs["y"] == 0.0) for e in plan.experiments)


def test_the_design_is_deterministic():
    a, b = design_plan(duration="short"), design_plan(duration="short")
    assert [e.inputs_sha256 for e in a.experiments] == [e.inputs_sha256 for e in b.experiments]


@pytest.mark.parametrize("kwargs, words", [
    (dict(sample_time_s=0.0), "sample time"), (dict(sample_time_s=-2e-4), "sample time"),
    (dict(sample_time_s=1e-7), "sample time"), (dict(sample_time_s=0.05), "sample time"),
    (dict(sample_time_s=float("nan")), "sample time"), (dict(sample_time_s="fast"), "sample time"),
    (dict(voltage_limits=(5.0, 1.0)), "LOW < HIGH"), (dict(voltage_limits=(float("nan"), 1.0)), "LOW < HIGH"),
    (dict(voltage_limits=(1.0,)), "two numbers"), (dict(axes=("1x",)), "axes"), (dict(axes=()), "axes"),
    (dict(axes=("y", "y")), "twice"), (dict(drive=("x",)), "not one of"), (dict(voltage_limits={"x": (0, 1)}), "not one"),
    (dict(duration="fast"), "duration"), (dict(duration=10.0), "scale"), (dict(step_hold_s=1e-3), "held"),
])
def test_bad_settings_are_refused_in_one_sentence(kwargs, words):
    with pytest.raises(InputError, match=words):
        design_plan(**kwargs)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lo=st.floats(-200.0, 100.0), width=st.floats(0.5, 300.0), ts=st.sampled_from([1e-4, 2e-4, 5e-4, 1e-3]))
def test_any_limits_and_sample_time_give_files_inside_the_limits_at_rest_at_both_ends(lo, width, ts):
    hi = lo + width
    plan = design_plan(sample_time_s=ts, voltage_limits=(lo, hi), duration="short")
    op = operating_voltage((lo, hi))
    assert plan.operating_voltage_v["y"] == op
    for e in plan.experiments:
        for ax in "yz":
            u = e.inputs[ax]
            assert lo <= u.min() and u.max() <= hi
            assert abs(u[0] - op) <= 1e-6 and u[0] == u[-1]
