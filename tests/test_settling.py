"""The one settling-time core (control.settling.band_settling_time) and its two readings: whole samples, interpolated."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ident.control.settling import band_settling_time, step_metrics
from piezo_ident.simulate.metrics import settling_time

TS = 2e-4

responses = st.lists(st.floats(-2.0, 3.0, allow_nan=False), min_size=2, max_size=60)


@settings(max_examples=300, deadline=None)
@given(y=responses, final=st.floats(0.5, 1.5), width=st.floats(0.01, 0.5))
def test_whole_samples_are_the_first_sample_inside_for_good(y, final, width):
    y = np.array(y)
    t = band_settling_time(y, final, width, TS)
    inside = np.abs(y - final) <= width
    if inside.all():
        assert t == 0.0
    elif not inside[-1]:
        assert t == math.inf
    else:
        k = round(t / TS)
        assert t == k * TS and 1 <= k < y.size
        assert inside[k:].all() and not inside[k - 1]


@settings(max_examples=300, deadline=None)
@given(y=responses, final=st.floats(0.5, 1.5), width=st.floats(0.01, 0.5))
def test_interpolated_time_lies_within_the_sample_before_the_whole_sample_time(y, final, width):
    y = np.array(y)
    whole = band_settling_time(y, final, width, TS)
    inter = band_settling_time(y, final, width, TS, interpolate=True)
    assert math.isinf(whole) == math.isinf(inter)
    if math.isfinite(whole) and whole > 0:
        assert 0.0 <= whole - inter <= TS * (1.0 + 1e-9)  # (1 - f) T, f in (0, 1]: to rounding of kT
    else:
        assert inter == whole


@settings(max_examples=200, deadline=None)
@given(y=responses, final=st.floats(0.5, 1.5), width=st.floats(0.01, 0.5), tail=st.integers(1, 20),
       interpolate=st.booleans())
def test_a_response_outside_the_band_in_its_tail_has_not_settled(y, final, width, tail, interpolate):
    y = np.array(y)
    t = band_settling_time(y, final, width, TS, interpolate=interpolate, tail_samples=tail)
    outside = np.flatnonzero(np.abs(y - final) > width)
    assert math.isinf(t) == (outside.size > 0 and outside[-1] >= y.size - tail)
    if math.isfinite(t):  # the tail decides only whether it settled, not when
        assert t == band_settling_time(y, final, width, TS, interpolate=interpolate)


def test_interpolation_finds_the_band_crossing_of_a_ramp_exactly():
    # y = 1 - 0.02 k crosses the band edge 0.95 (final 0.9, half-width 0.05) at k = 2.5
    y = np.concatenate([1.0 - 0.02 * np.arange(6), np.full(20, 0.9)])
    assert band_settling_time(y, 0.9, 0.05, TS, interpolate=True) == pytest.approx(2.5 * TS, rel=1e-12)
    assert band_settling_time(y, 0.9, 0.05, TS) == pytest.approx(3 * TS, rel=1e-15)


def test_the_validation_and_the_design_call_the_core():
    t = np.arange(400) * TS
    y = 3.0 * (1.0 - np.exp(-t / 4e-3))
    whole, final = settling_time(y, 3.0, 0.05, TS)
    n_tail = round(0.1 * y.size)
    assert final == np.mean(y[-n_tail:])
    assert whole == band_settling_time(y, final, 0.05 * 3.0, TS, tail_samples=n_tail)
    design = step_metrics(y, TS, band=0.05, reference=3.0, final=final).settling_time_s
    assert design == band_settling_time(y, final, 0.05 * 3.0, TS, interpolate=True)
    assert design <= whole < design + TS
